/* The pump link's wire format: see pump_proto.h and docs/pump_protocol.md. */
#include "pump_proto.h"

uint16_t pp_crc16(const uint8_t *data, size_t n) {
    /* CRC-16/CCITT-FALSE: poly 0x1021, init 0xFFFF, no reflection, no final xor. Bitwise:
     * 8 shifts per byte is ~100 cycles on the AVR, 2.4 kB/s at most: no table needed. */
    uint16_t crc = 0xFFFFu;
    for (size_t i = 0; i < n; i++) {
        crc ^= (uint16_t)((uint16_t)data[i] << 8);
        for (uint8_t b = 0; b < 8; b++) {
            crc = (crc & 0x8000u) ? (uint16_t)((crc << 1) ^ 0x1021u) : (uint16_t)(crc << 1);
        }
    }
    return crc;
}

size_t pp_cobs_encode(const uint8_t *in, size_t n, uint8_t *out) {
    size_t code_at = 0, o = 1;
    uint8_t code = 1;
    for (size_t i = 0; i < n; i++) {
        if (in[i] == 0) {
            out[code_at] = code;
            code_at = o++;
            code = 1;
        } else {
            out[o++] = in[i];
            if (++code == 0xFFu) {
                out[code_at] = code;
                code_at = o++;
                code = 1;
            }
        }
    }
    /* A block that ended exactly at a full 254-byte run with nothing after it needs no
     * trailing code byte (the Python cobs package's encoding) */
    if (code == 1 && n > 0 && code_at == o - 1 && in[n - 1] != 0) {
        return o - 1;
    }
    out[code_at] = code;
    return o;
}

int pp_cobs_decode(const uint8_t *in, size_t n, uint8_t *out, size_t cap, size_t *out_n) {
    size_t i = 0, o = 0;
    while (i < n) {
        uint8_t code = in[i++];
        if (code == 0) {
            return -1;
        }
        size_t end = i + code - 1u;
        if (end > n) {
            return -1;
        }
        while (i < end) {
            if (in[i] == 0 || o >= cap) {
                return -1;
            }
            out[o++] = in[i++];
        }
        if (i < n && code < 0xFFu) {
            if (o >= cap) {
                return -1;
            }
            out[o++] = 0;
        }
    }
    *out_n = o;
    return 0;
}

int pp_payload_size(uint8_t type) {
    switch (type) {
    case PP_SETPOINT:
        return PP_SETPOINT_BYTES;
    case PP_HEARTBEAT:
    case PP_VENT:
    case PP_RESET_FAULT:
    case PP_IDENTIFY:
        return 0;
    case PP_TELEMETRY:
        return PP_TELEMETRY_BYTES;
    case PP_ACK:
    case PP_NACK:
        return PP_ACK_BYTES;
    case PP_IDENTITY:
        return PP_IDENTITY_BYTES;
    default:
        return -1;
    }
}

static int accepted_by(uint8_t type, enum pp_side side) {
    int to_mcu = type == PP_SETPOINT || type == PP_HEARTBEAT || type == PP_VENT ||
                 type == PP_RESET_FAULT || type == PP_IDENTIFY;
    return side == PP_SIDE_MCU ? to_mcu : (pp_payload_size(type) >= 0 && !to_mcu);
}

static enum pp_result check_fields(const pp_frame *f) {
    const uint8_t *p = f->payload;
    switch (f->type) {
    case PP_TELEMETRY:
        return (pp_get_u16(p + 12) & (uint16_t)~PP_FLAGS_ALL) ? PP_ERR_FIELD : PP_OK;
    case PP_ACK:
        return p[2] <= PP_ACK_DUPLICATE ? PP_OK : PP_ERR_FIELD;
    case PP_NACK:
        return (p[2] >= PP_NACK_ABOVE_CEILING && p[2] <= PP_NACK_STALE) ? PP_OK : PP_ERR_FIELD;
    case PP_IDENTITY:
        /* reset cause: the four MCUSR bits; limits source: 0 EEPROM, 1 defaults */
        return ((p[1] & 0xF0u) || p[22] > 1u) ? PP_ERR_FIELD : PP_OK;
    default:
        return PP_OK;
    }
}

enum pp_result pp_decode(const uint8_t *enc, size_t n, enum pp_side side, pp_frame *f) {
    uint8_t raw[PP_MAX_ENCODED_BYTES];
    size_t len = 0;
    f->type = 0;
    f->sequence = 0;
    f->length = 0;
    if (n > PP_MAX_ENCODED_BYTES) {
        return PP_ERR_OVERSIZE;
    }
    if (pp_cobs_decode(enc, n, raw, sizeof raw, &len) != 0) {
        return PP_ERR_COBS;
    }
    if (len < PP_HEADER_BYTES + PP_CRC_BYTES) {
        return PP_ERR_SHORT;
    }
    size_t body = len - PP_CRC_BYTES;
    if (pp_get_u16(raw + body) != pp_crc16(raw, body)) {
        return PP_ERR_CRC;
    }
    f->type = raw[1];
    f->sequence = pp_get_u16(raw + 2);
    f->length = 0;
    if (raw[0] != PP_VERSION) {
        return PP_ERR_VERSION;
    }
    size_t payload = body - PP_HEADER_BYTES;
    if (pp_get_u16(raw + 4) != payload) {
        return PP_ERR_LENGTH;
    }
    int size = pp_payload_size(f->type);
    if (size < 0 || !accepted_by(f->type, side)) {
        return PP_ERR_TYPE;
    }
    if ((size_t)size != payload) {
        return PP_ERR_PAYLOAD_SIZE;
    }
    f->length = (uint8_t)payload;
    for (size_t i = 0; i < payload; i++) {
        f->payload[i] = raw[PP_HEADER_BYTES + i];
    }
    return check_fields(f);
}

size_t pp_encode(uint8_t type, uint16_t sequence, const uint8_t *payload, uint8_t length,
                 uint8_t *out) {
    uint8_t raw[PP_MAX_FRAME_BYTES];
    if (length > PP_MAX_PAYLOAD) {
        return 0;
    }
    raw[0] = PP_VERSION;
    raw[1] = type;
    pp_put_u16(raw + 2, sequence);
    pp_put_u16(raw + 4, length);
    for (uint8_t i = 0; i < length; i++) {
        raw[PP_HEADER_BYTES + i] = payload[i];
    }
    size_t body = PP_HEADER_BYTES + length;
    pp_put_u16(raw + body, pp_crc16(raw, body));
    size_t n = pp_cobs_encode(raw, body + PP_CRC_BYTES, out);
    out[n] = 0;
    return n + 1;
}

int pp_sequence_newer(uint16_t a, uint16_t b) {
    uint16_t d = (uint16_t)(a - b);
    return d != 0 && d < 0x8000u;
}
