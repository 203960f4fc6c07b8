/* Native test shim (tests/test_firmware_core.py, via ctypes): the portable core behind flat
 * functions, one state, its output collected in a buffer. Never built for the MCU. */
#include <string.h>

#include "pump_core.h"

static pc_state state;
static uint8_t out[4096];
static unsigned out_len;

static void collect(void *ctx, const uint8_t *data, uint8_t n) {
    (void)ctx;
    if (out_len + n <= sizeof out) {
        memcpy(out + out_len, data, n);
        out_len += n;
    }
}

void shim_init(const int16_t lim[4], uint16_t host_timeout_ms, uint16_t max_pressure_s,
               uint32_t now_ms) {
    pc_limits l = {lim[0], lim[1], lim[2], lim[3], host_timeout_ms, max_pressure_s};
    pc_identity id = {0x0100u, 0x12345678u, 8u, 0u};
    out_len = 0;
    pc_init(&state, &l, &id, now_ms, collect, 0);
}

void shim_rx(const uint8_t *data, unsigned n, uint32_t now_ms) {
    for (unsigned i = 0; i < n; i++) {
        pc_rx_byte(&state, data[i], now_ms);
    }
}

void shim_tick(uint32_t now_ms, int16_t g, int16_t v, int sensor_fault) {
    int16_t p[2] = {g, v};
    pc_tick(&state, now_ms, p, p, sensor_fault ? PC_SENSOR_FAULT : PC_SENSOR_OK);
}

void shim_telemetry(uint32_t now_ms) { pc_send_telemetry(&state, now_ms); }

/* Copy out (and clear) what the core wrote; returns the byte count. */
unsigned shim_take(uint8_t *buf, unsigned cap) {
    unsigned n = out_len < cap ? out_len : cap;
    memcpy(buf, out, n);
    memmove(out, out + n, out_len - n);
    out_len -= n;
    return n;
}

unsigned shim_rejected(void) { return state.n_rejected; }
unsigned shim_rx_frames(void) { return state.n_rx_frames; }

/* The decoder alone: result code; on PP_OK the frame's type, sequence, payload. */
int shim_decode(const uint8_t *enc, unsigned n, int side, uint8_t *type, uint16_t *seq,
                uint8_t *payload, uint8_t *length) {
    pp_frame f;
    enum pp_result r = pp_decode(enc, n, (enum pp_side)side, &f);
    *type = f.type;
    *seq = f.sequence;
    *length = f.length;
    memcpy(payload, f.payload, f.length);
    return (int)r;
}

unsigned shim_encode(uint8_t type, uint16_t seq, const uint8_t *payload, uint8_t n,
                     uint8_t *enc) {
    return (unsigned)pp_encode(type, seq, payload, n, enc);
}

unsigned shim_cobs_encode(const uint8_t *in, unsigned n, uint8_t *enc) {
    return (unsigned)pp_cobs_encode(in, n, enc);
}

uint16_t shim_crc16(const uint8_t *data, unsigned n) { return pp_crc16(data, n); }
