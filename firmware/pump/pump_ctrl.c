/* The pressure control law: see pump_ctrl.h. */
#include "pump_ctrl.h"

void pctl_reset(pctl_channel *c) {
    c->integral = 0.0f;
    c->bleeding = 0;
    c->stuck_s = 0.0f;
    c->stuck_from_kpa = c->filtered_kpa;
}

int pctl_step(pctl_channel *c, float setpoint_kpa, float raw_kpa, uint8_t venting,
              pctl_out *out) {
    c->filtered_kpa += PCTL_FILTER_ALPHA * (raw_kpa - c->filtered_kpa);
    float x = c->filtered_kpa;
    if (venting) {
        pctl_reset(c);
        out->duty = 0.0f;
        out->valve = 1;
        return 0;
    }
    float e = setpoint_kpa - x;
    /* bleed: a lower setpoint is reached through the vent valve, not by waiting for leaks */
    if (e < -PCTL_BLEED_ON_KPA) {
        c->bleeding = 1;
    } else if (e > -PCTL_BLEED_OFF_KPA) {
        c->bleeding = 0;
    }
    out->valve = c->bleeding;
    if (setpoint_kpa <= 0.0f || c->bleeding) {
        c->integral = 0.0f;
        out->duty = 0.0f;
        c->stuck_s = 0.0f;
        return 0;
    }
    float u_p = PCTL_KP * e + PCTL_FF * setpoint_kpa;
    float u = u_p + c->integral;
    /* conditional integration (anti-windup): near the setpoint, and only while the output is
     * not saturated in the direction the error pushes */
    if (e < PCTL_I_BAND_KPA && e > -PCTL_I_BAND_KPA &&
        !((u >= 1.0f && e > 0.0f) || (u <= 0.0f && e < 0.0f))) {
        c->integral += PCTL_KI * e * PCTL_DT_S;
        if (c->integral > 1.0f) {
            c->integral = 1.0f;
        } else if (c->integral < -0.5f) {
            c->integral = -0.5f;
        }
    }
    u = u_p + c->integral;
    out->duty = u < 0.0f ? 0.0f : (u > 1.0f ? 1.0f : u);
    if (out->duty >= PCTL_STUCK_DUTY && e > PCTL_STUCK_KPA) {
        if (c->stuck_s == 0.0f) {
            c->stuck_from_kpa = x;
        }
        c->stuck_s += PCTL_DT_S;
        if (x - c->stuck_from_kpa >= PCTL_STUCK_KPA) {
            c->stuck_s = 0.0f; /* it moves: start again */
        } else if (c->stuck_s >= PCTL_STUCK_S) {
            return 1;
        }
    } else {
        c->stuck_s = 0.0f;
    }
    return 0;
}
