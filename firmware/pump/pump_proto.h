/* The pump link's wire format (docs/pump_protocol.md), portable C: the same source is built
 * for the ATmega328P and natively for the tests (tests/test_firmware_core.py), which check it
 * against the Python codec (protocols/pump.py) byte for byte.
 *
 * One frame = COBS(header + payload + CRC) 0x00; header: version u8, type u8, sequence u16 LE,
 * length u16 LE; CRC-16/CCITT-FALSE over header + payload, u16 LE. */
#ifndef PUMP_PROTO_H
#define PUMP_PROTO_H

#include <stddef.h>
#include <stdint.h>

#define PP_VERSION 2u
/* Protocol minor version: 1 added IDENTIFY / IDENTITY and the MAX_TIME_VENTED flag. */
#define PP_MINOR 1u
#define PP_HEADER_BYTES 6u
#define PP_CRC_BYTES 2u
#define PP_MAX_FRAME_BYTES 64u                         /* decoded: the receive buffer */
#define PP_MAX_ENCODED_BYTES (PP_MAX_FRAME_BYTES + PP_MAX_FRAME_BYTES / 254u + 1u)
#define PP_MAX_PAYLOAD (PP_MAX_FRAME_BYTES - PP_HEADER_BYTES - PP_CRC_BYTES)

enum pp_type {
    PP_SETPOINT = 0x01,
    PP_HEARTBEAT = 0x02,
    PP_VENT = 0x03,
    PP_RESET_FAULT = 0x04,
    PP_IDENTIFY = 0x05,
    PP_TELEMETRY = 0x81,
    PP_ACK = 0x82,
    PP_NACK = 0x83,
    PP_IDENTITY = 0x84,
};

/* Decode results, in the order of the Python codec's checks (protocols/pump.py ERROR_KINDS) */
enum pp_result {
    PP_OK = 0,
    PP_ERR_COBS = 1,
    PP_ERR_SHORT = 2,
    PP_ERR_OVERSIZE = 3,
    PP_ERR_CRC = 4,
    PP_ERR_VERSION = 5,
    PP_ERR_LENGTH = 6,
    PP_ERR_TYPE = 7,
    PP_ERR_PAYLOAD_SIZE = 8,
    PP_ERR_FIELD = 9,
};

/* Which side decodes: a side accepts only what the other side sends. */
enum pp_side { PP_SIDE_MCU = 0, PP_SIDE_HOST = 1 };

enum pp_flag {
    PP_FLAG_OVERPRESSURE_VENTED = 0x01,
    PP_FLAG_HOST_TIMEOUT_VENTED = 0x02,
    PP_FLAG_FAULT = 0x04,
    PP_FLAG_VENTING = 0x08,
    PP_FLAG_CEILING_HIT = 0x10,
    PP_FLAG_MAX_TIME_VENTED = 0x20,
};
#define PP_FLAGS_LATCHED                                                                     \
    (PP_FLAG_OVERPRESSURE_VENTED | PP_FLAG_HOST_TIMEOUT_VENTED | PP_FLAG_FAULT |              \
     PP_FLAG_MAX_TIME_VENTED)
#define PP_FLAGS_ALL (PP_FLAGS_LATCHED | PP_FLAG_VENTING | PP_FLAG_CEILING_HIT)

enum pp_ack_result { PP_ACK_OK = 0, PP_ACK_DUPLICATE = 1 };
enum pp_nack_reason {
    PP_NACK_ABOVE_CEILING = 1,
    PP_NACK_BEYOND_VACUUM_LIMIT = 2,
    PP_NACK_OUT_OF_RANGE = 3,
    PP_NACK_FAULT_LATCHED = 4,
    PP_NACK_MALFORMED = 5,
    PP_NACK_STALE = 6,
};

#define PP_TELEMETRY_BYTES 14u
#define PP_ACK_BYTES 3u
#define PP_SETPOINT_BYTES 4u
#define PP_IDENTITY_BYTES 23u

typedef struct {
    uint8_t type;
    uint16_t sequence;
    uint8_t length;
    uint8_t payload[PP_MAX_PAYLOAD];
} pp_frame;

uint16_t pp_crc16(const uint8_t *data, size_t n);
/* COBS-encode n bytes into out (n + n / 254 + 1 bytes at most), no delimiter; returns the
 * encoded length. */
size_t pp_cobs_encode(const uint8_t *in, size_t n, uint8_t *out);
/* COBS-decode; 0 and *out_n on success, -1 when invalid or longer than cap. */
int pp_cobs_decode(const uint8_t *in, size_t n, uint8_t *out, size_t cap, size_t *out_n);
/* Payload size of a type (-1: not a type of the protocol). */
int pp_payload_size(uint8_t type);
/* Strictly decode one COBS-encoded frame (without its delimiter) as `side` receives it.
 * From PP_ERR_VERSION on, f->type and f->sequence are set (the CRC passed). */
enum pp_result pp_decode(const uint8_t *enc, size_t n, enum pp_side side, pp_frame *f);
/* Header + payload + CRC, COBS-encoded, plus the delimiter, into out (room for
 * PP_MAX_ENCODED_BYTES + 1); returns the bytes to write. */
size_t pp_encode(uint8_t type, uint16_t sequence, const uint8_t *payload, uint8_t length,
                 uint8_t *out);
/* a follows b in wrap-around (RFC 1982) order on u16 */
int pp_sequence_newer(uint16_t a, uint16_t b);

static inline void pp_put_u16(uint8_t *p, uint16_t v) {
    p[0] = (uint8_t)v;
    p[1] = (uint8_t)(v >> 8);
}
static inline void pp_put_u32(uint8_t *p, uint32_t v) {
    p[0] = (uint8_t)v;
    p[1] = (uint8_t)(v >> 8);
    p[2] = (uint8_t)(v >> 16);
    p[3] = (uint8_t)(v >> 24);
}
static inline uint16_t pp_get_u16(const uint8_t *p) { return (uint16_t)(p[0] | (p[1] << 8)); }

#endif
