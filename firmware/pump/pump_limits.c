/* The limits record: see pump_limits.h. */
#include "pump_limits.h"

const pc_limits pl_defaults = {
    4000,  /* gripper ceiling 40 kPa: finger burst risk above */
    -1000, /* vacuum limit -10 kPa: deeper pulls the film onto the lens */
    4500,  /* overpressure trip 45 kPa: 5 kPa above the ceiling, clear of noise */
    -1200, /* vacuum trip -12 kPa: 2 kPa beyond the limit */
    250,   /* host timeout: 5 heartbeat intervals */
    600,   /* max time at a non-zero setpoint without a new SETPOINT, s */
};

static int consistent(const pc_limits *l) {
    return l->gripper_ceiling > 0 && l->overpressure_trip > l->gripper_ceiling &&
           l->overpressure_trip < PL_SENSOR_RANGE && l->vacuum_limit < 0 &&
           l->vacuum_trip < l->vacuum_limit && l->vacuum_trip > -PL_SENSOR_RANGE &&
           l->host_timeout_ms >= 20u && l->host_timeout_ms <= 5000u && l->max_pressure_s >= 1u &&
           l->max_pressure_s <= 3600u;
}

int pl_load(const uint8_t rec[PL_RECORD_BYTES], pc_limits *out) {
    *out = pl_defaults;
    if (rec[0] != 'P' || rec[1] != 'L' || rec[2] != PL_LAYOUT ||
        pp_get_u16(rec + 15) != pp_crc16(rec, 15)) {
        return 0;
    }
    pc_limits l = {
        (int16_t)pp_get_u16(rec + 3), (int16_t)pp_get_u16(rec + 5),
        (int16_t)pp_get_u16(rec + 7), (int16_t)pp_get_u16(rec + 9),
        pp_get_u16(rec + 11),         pp_get_u16(rec + 13),
    };
    if (!consistent(&l)) {
        return 0;
    }
    *out = l;
    return 1;
}

void pl_store(const pc_limits *lim, uint8_t rec[PL_RECORD_BYTES]) {
    rec[0] = 'P';
    rec[1] = 'L';
    rec[2] = PL_LAYOUT;
    pp_put_u16(rec + 3, (uint16_t)lim->gripper_ceiling);
    pp_put_u16(rec + 5, (uint16_t)lim->vacuum_limit);
    pp_put_u16(rec + 7, (uint16_t)lim->overpressure_trip);
    pp_put_u16(rec + 9, (uint16_t)lim->vacuum_trip);
    pp_put_u16(rec + 11, lim->host_timeout_ms);
    pp_put_u16(rec + 13, lim->max_pressure_s);
    pp_put_u16(rec + 15, pp_crc16(rec, 15));
}
