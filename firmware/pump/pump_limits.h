/* The limits record in EEPROM (portable: the board reads the bytes, this checks them).
 * Layout (little-endian): 'P' 'L', layout 1, i16 gripper_ceiling, i16 vacuum_limit,
 * i16 overpressure_trip, i16 vacuum_trip (0.01 kPa), u16 host_timeout_ms, u16 max_pressure_s,
 * u16 CRC-16/CCITT-FALSE over the 15 bytes before it. `python -m hal_sim limits` writes it
 * (hal_sim.pump_firmware.FirmwareLimits). */
#ifndef PUMP_LIMITS_H
#define PUMP_LIMITS_H

#include <stdint.h>

#include "pump_core.h"

#define PL_RECORD_BYTES 17u
#define PL_LAYOUT 1u
/* The fitted sensors' measuring range (XGZP6847A, 0..100 kPa and -100..0 kPa): a limit must
 * leave a trip level the sensor can still read. */
#define PL_SENSOR_RANGE 10000 /* 0.01 kPa */

/* The defaults (docs/pump_firmware.md): the values of config.toml [sim.pumps] and
 * [sim.pump_mcu], which the emulator enforces. */
extern const pc_limits pl_defaults;

/* 1 and *out when the record is intact and consistent, else 0 and *out = the defaults. */
int pl_load(const uint8_t rec[PL_RECORD_BYTES], pc_limits *out);
/* The record for lim (tools, tests). */
void pl_store(const pc_limits *lim, uint8_t rec[PL_RECORD_BYTES]);

#endif
