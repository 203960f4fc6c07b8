/* The pump firmware's message state machine, portable C (no AVR headers): the same source
 * runs on the ATmega328P (main.c feeds it bytes, ticks and pressures) and natively in the
 * tests. It owns everything docs/pump_protocol.md specifies on the MCU side: the receive
 * buffer, ACK/NACK and their reasons in order, the repeat and newer-sequence rules,
 * heartbeats, the host timeout, the trips, the latches and the telemetry frame. It decides;
 * the board code (main.c) actuates the state it leaves (venting, setpoints). */
#ifndef PUMP_CORE_H
#define PUMP_CORE_H

#include <stdint.h>

#include "pump_proto.h"

/* Limits in force, wire units (0.01 kPa, ms, s): stored in EEPROM (pump_limits.c). */
typedef struct {
    int16_t gripper_ceiling;   /* SETPOINT gripper above: NACK ABOVE_CEILING */
    int16_t vacuum_limit;      /* SETPOINT sensor below (deeper): NACK BEYOND_VACUUM_LIMIT */
    int16_t overpressure_trip; /* measured gripper above: vent, OVERPRESSURE latched */
    int16_t vacuum_trip;       /* measured sensor below: vent, OVERPRESSURE latched */
    uint16_t host_timeout_ms;  /* no valid host frame for this long: vent, HOST_TIMEOUT */
    uint16_t max_pressure_s;   /* at a non-zero setpoint this long since the last accepted
                                  SETPOINT: vent, MAX_TIME latched */
} pc_limits;

/* What the identity message reports besides the limits. */
typedef struct {
    uint16_t firmware_version; /* major << 8 | minor */
    uint32_t build_id;         /* the source's identity (git commit, first 32 bits) */
    uint8_t reset_cause;       /* MCUSR at boot: 1 power-on, 2 external, 4 brown-out, 8 WDT */
    uint8_t limits_default;    /* 1: the EEPROM record was bad, the defaults are in force */
} pc_identity;

typedef void (*pc_write_fn)(void *ctx, const uint8_t *data, uint8_t n);

typedef struct {
    pc_limits lim;
    pc_identity id;
    pc_write_fn write;
    void *ctx;
    uint8_t flags; /* latched bits and CEILING_HIT (VENTING is `venting`) */
    uint8_t venting;
    int16_t setpoint[2]; /* in force: gripper, sensor (0 while vented) */
    uint16_t tx_sequence;
    /* the last command answered: sequence, type, payload, and its answer */
    uint8_t have_last;
    uint16_t last_sequence;
    uint8_t last_type;
    uint8_t last_payload[PP_SETPOINT_BYTES];
    uint8_t last_reply_type;
    uint8_t last_reply_code;
    uint32_t last_rx_ms;
    uint32_t setpoint_since_ms;
    int16_t measured[2]; /* what telemetry reports (filtered, saturated) */
    /* receive buffer: encoded bytes up to a 0x00 */
    uint8_t rx[PP_MAX_ENCODED_BYTES];
    uint8_t rx_len;
    uint8_t rx_overflow;
    /* counters (diagnosis, tests) */
    uint16_t n_rx_frames, n_rejected, n_acks, n_nacks, n_trips, n_timeouts;
} pc_state;

/* Sensor verdict per tick. */
enum pc_sensor { PC_SENSOR_OK = 0, PC_SENSOR_FAULT = 1 };

/* Boot: vented, HOST_TIMEOUT latched, no command remembered, first frame numbered 0. Writes
 * the lone 0x00 that ends whatever partial frame the host holds. */
void pc_init(pc_state *s, const pc_limits *lim, const pc_identity *id, uint32_t now_ms,
             pc_write_fn write, void *ctx);
/* One received byte at MCU time now_ms (answers are written from here). */
void pc_rx_byte(pc_state *s, uint8_t byte, uint32_t now_ms);
/* One control tick: raw calibrated pressures (trip check, unfiltered), the filtered ones
 * telemetry reports, and the board's sensor verdict. */
void pc_tick(pc_state *s, uint32_t now_ms, const int16_t raw[2], const int16_t filtered[2],
             enum pc_sensor sensor);
/* Latch FAULT (a failed self-check of the board): pumps off, vents open. */
void pc_fault(pc_state *s);
/* Write one TELEMETRY frame (the caller keeps the 50 Hz schedule). */
void pc_send_telemetry(pc_state *s, uint32_t now_ms);
/* Telemetry flags now (VENTING included). */
uint8_t pc_flags(const pc_state *s);

#endif
