/* The pump firmware's message state machine: see pump_core.h and docs/pump_protocol.md. */
#include "pump_core.h"

static void send(pc_state *s, uint8_t type, const uint8_t *payload, uint8_t n) {
    uint8_t out[PP_MAX_ENCODED_BYTES + 1];
    uint8_t len = (uint8_t)pp_encode(type, s->tx_sequence, payload, n, out);
    s->tx_sequence++; /* one counter for every frame: the host counts gaps */
    s->write(s->ctx, out, len);
}

static void reply(pc_state *s, uint8_t type, uint16_t acked, uint8_t code) {
    uint8_t p[PP_ACK_BYTES];
    pp_put_u16(p, acked);
    p[2] = code;
    if (type == PP_ACK) {
        s->n_acks++;
    } else {
        s->n_nacks++;
    }
    send(s, type, p, sizeof p);
}

static void vent(pc_state *s) {
    s->venting = 1;
    s->setpoint[0] = s->setpoint[1] = 0;
}

void pc_init(pc_state *s, const pc_limits *lim, const pc_identity *id, uint32_t now_ms,
             pc_write_fn write, void *ctx) {
    uint8_t *p = (uint8_t *)s;
    for (unsigned i = 0; i < sizeof *s; i++) {
        p[i] = 0;
    }
    s->lim = *lim;
    s->id = *id;
    s->write = write;
    s->ctx = ctx;
    s->flags = PP_FLAG_HOST_TIMEOUT_VENTED; /* nobody has talked yet */
    vent(s);
    s->last_rx_ms = now_ms;
    uint8_t zero = 0;
    write(ctx, &zero, 1);
}

uint8_t pc_flags(const pc_state *s) {
    return (uint8_t)(s->flags | (s->venting ? PP_FLAG_VENTING : 0));
}

void pc_fault(pc_state *s) {
    s->flags |= PP_FLAG_FAULT;
    vent(s);
}

static void send_identity(pc_state *s) {
    uint8_t p[PP_IDENTITY_BYTES];
    const pc_limits *l = &s->lim;
    p[0] = PP_MINOR;
    p[1] = s->id.reset_cause;
    pp_put_u16(p + 2, s->id.firmware_version);
    pp_put_u32(p + 4, s->id.build_id);
    pp_put_u16(p + 8, (uint16_t)l->gripper_ceiling);
    pp_put_u16(p + 10, (uint16_t)l->vacuum_limit);
    pp_put_u16(p + 12, (uint16_t)l->overpressure_trip);
    pp_put_u16(p + 14, (uint16_t)l->vacuum_trip);
    pp_put_u16(p + 16, l->host_timeout_ms);
    pp_put_u16(p + 18, l->max_pressure_s);
    pp_put_u16(p + 20, 1000u / 50u); /* telemetry period, ms (50 Hz) */
    p[22] = s->id.limits_default;
    send(s, PP_IDENTITY, p, sizeof p);
}

/* A command's answer (not a repeat, not stale): apply it or refuse it. */
static uint8_t command(pc_state *s, const pp_frame *f, uint8_t *code) {
    if (f->type == PP_VENT) {
        vent(s);
        *code = PP_ACK_OK;
        return PP_ACK;
    }
    if (f->type == PP_RESET_FAULT) {
        s->flags &= (uint8_t)~PP_FLAGS_LATCHED;
        *code = PP_ACK_OK;
        return PP_ACK;
    }
    int16_t g = (int16_t)pp_get_u16(f->payload), v = (int16_t)pp_get_u16(f->payload + 2);
    uint8_t reason = 0;
    if (s->flags & PP_FLAGS_LATCHED) {
        reason = PP_NACK_FAULT_LATCHED;
    } else if (g > s->lim.gripper_ceiling) {
        reason = PP_NACK_ABOVE_CEILING;
    } else if (v < s->lim.vacuum_limit) {
        reason = PP_NACK_BEYOND_VACUUM_LIMIT;
    } else if (g < 0 || v > 0) {
        reason = PP_NACK_OUT_OF_RANGE;
    }
    if (reason) {
        if (reason != PP_NACK_FAULT_LATCHED) {
            s->flags |= PP_FLAG_CEILING_HIT;
        }
        *code = reason;
        return PP_NACK;
    }
    s->flags &= (uint8_t)~PP_FLAG_CEILING_HIT;
    s->venting = 0;
    s->setpoint[0] = g;
    s->setpoint[1] = v;
    *code = PP_ACK_OK;
    return PP_ACK;
}

static int same_as_last(const pc_state *s, const pp_frame *f) {
    if (!s->have_last || f->sequence != s->last_sequence || f->type != s->last_type) {
        return 0;
    }
    for (uint8_t i = 0; i < f->length; i++) {
        if (f->payload[i] != s->last_payload[i]) {
            return 0;
        }
    }
    return 1;
}

static void handle(pc_state *s, const uint8_t *enc, uint8_t n, uint32_t now_ms) {
    pp_frame f;
    enum pp_result r = pp_decode(enc, n, PP_SIDE_MCU, &f);
    if (r != PP_OK) {
        s->n_rejected++;
        if (r >= PP_ERR_VERSION) { /* the CRC passed: the sender can be told */
            reply(s, PP_NACK, f.sequence, PP_NACK_MALFORMED);
        }
        return; /* a corrupt frame is no sign of life */
    }
    s->n_rx_frames++;
    s->last_rx_ms = now_ms;
    if (f.type == PP_HEARTBEAT) {
        return;
    }
    if (f.type == PP_IDENTIFY) { /* no state: not sequence-checked, like a heartbeat */
        send_identity(s);
        return;
    }
    if (s->have_last) {
        if (same_as_last(s, &f)) { /* a retry: the same answer, not applied again */
            uint8_t code = s->last_reply_type == PP_ACK ? PP_ACK_DUPLICATE : s->last_reply_code;
            reply(s, s->last_reply_type, f.sequence, code);
            return;
        }
        if (!pp_sequence_newer(f.sequence, s->last_sequence)) {
            reply(s, PP_NACK, f.sequence, PP_NACK_STALE); /* the memory stays */
            return;
        }
    }
    uint8_t code = 0;
    uint8_t type = command(s, &f, &code);
    if (type == PP_ACK && f.type == PP_SETPOINT) {
        s->setpoint_since_ms = now_ms;
    }
    s->have_last = 1;
    s->last_sequence = f.sequence;
    s->last_type = f.type;
    for (uint8_t i = 0; i < PP_SETPOINT_BYTES; i++) {
        s->last_payload[i] = i < f.length ? f.payload[i] : 0;
    }
    s->last_reply_type = type;
    s->last_reply_code = code;
    reply(s, type, f.sequence, code);
}

void pc_rx_byte(pc_state *s, uint8_t byte, uint32_t now_ms) {
    if (byte != 0) {
        if (s->rx_overflow || s->rx_len >= PP_MAX_ENCODED_BYTES) {
            s->rx_overflow = 1; /* discarded as it arrives: memory stays bounded */
            s->rx_len = 0;
        } else {
            s->rx[s->rx_len++] = byte;
        }
        return;
    }
    if (s->rx_overflow) {
        s->n_rejected++;
    } else if (s->rx_len) {
        handle(s, s->rx, s->rx_len, now_ms);
    }
    s->rx_len = 0;
    s->rx_overflow = 0;
}

void pc_tick(pc_state *s, uint32_t now_ms, const int16_t raw[2], const int16_t filtered[2],
             enum pc_sensor sensor) {
    s->measured[0] = filtered[0];
    s->measured[1] = filtered[1];
    if (sensor != PC_SENSOR_OK) {
        if (!(s->flags & PP_FLAG_FAULT)) {
            pc_fault(s); /* not a trusted pressure: not also a trip */
        }
    } else if ((raw[0] > s->lim.overpressure_trip || raw[1] < s->lim.vacuum_trip) &&
               !(s->flags & PP_FLAG_OVERPRESSURE_VENTED)) {
        s->flags |= PP_FLAG_OVERPRESSURE_VENTED;
        s->n_trips++;
        vent(s);
    }
    if ((uint32_t)(now_ms - s->last_rx_ms) > s->lim.host_timeout_ms &&
        !(s->flags & PP_FLAG_HOST_TIMEOUT_VENTED)) {
        s->flags |= PP_FLAG_HOST_TIMEOUT_VENTED;
        s->n_timeouts++;
        s->have_last = 0; /* a new host session may reuse any sequence number */
        vent(s);
    }
    if (!s->venting && (s->setpoint[0] != 0 || s->setpoint[1] != 0) &&
        (uint32_t)(now_ms - s->setpoint_since_ms) >= (uint32_t)s->lim.max_pressure_s * 1000u) {
        s->flags |= PP_FLAG_MAX_TIME_VENTED;
        vent(s);
    }
}

void pc_send_telemetry(pc_state *s, uint32_t now_ms) {
    uint8_t p[PP_TELEMETRY_BYTES];
    pp_put_u32(p, now_ms);
    pp_put_u16(p + 4, (uint16_t)s->measured[0]);
    pp_put_u16(p + 6, (uint16_t)s->measured[1]);
    pp_put_u16(p + 8, (uint16_t)s->setpoint[0]);
    pp_put_u16(p + 10, (uint16_t)s->setpoint[1]);
    pp_put_u16(p + 12, pc_flags(s));
    send(s, PP_TELEMETRY, p, sizeof p);
}
