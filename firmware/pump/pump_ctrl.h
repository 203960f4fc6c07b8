/* The per-channel pressure control law and sensor checks, portable C (float: the AVR's
 * software float costs ~3 % of the 2 ms tick). Both channels are handled in "magnitude" form:
 * x = +p for the gripper (positive gauge), x = -p for the sensor (vacuum), so one law serves
 * both. See docs/pump_firmware.md. */
#ifndef PUMP_CTRL_H
#define PUMP_CTRL_H

#include <stdint.h>

#define PCTL_DT_S 0.002f        /* control tick */
#ifndef PCTL_KP
#define PCTL_KP 0.08f           /* duty per kPa of error */
#endif
#ifndef PCTL_KI
#define PCTL_KI 0.6f            /* duty per kPa.s */
#endif
/* integrate only within this band of the setpoint (no windup while the pump rises) */
#ifndef PCTL_I_BAND_KPA
#define PCTL_I_BAND_KPA 1.0f
#endif
#ifndef PCTL_FF
#define PCTL_FF 0.0f /* duty per kPa of setpoint: holding takes ~1 % duty, none needed */
#endif
#ifndef PCTL_BLEED_ON_KPA
#define PCTL_BLEED_ON_KPA 1.5f  /* above the setpoint by this: bleed through the vent valve */
#endif
#ifndef PCTL_BLEED_OFF_KPA
#define PCTL_BLEED_OFF_KPA 0.3f /* ... until within this */
#endif
#ifndef PCTL_FILTER_ALPHA
#define PCTL_FILTER_ALPHA 0.22f /* first-order filter at 500 Hz: ~20 Hz corner */
#endif
/* Stuck sensor / dead pump: the pump at >= 90 % duty for this long without the pressure
 * moving PCTL_STUCK_KPA towards the setpoint is a FAULT. */
#define PCTL_STUCK_DUTY 0.9f
#define PCTL_STUCK_S 2.0f
#define PCTL_STUCK_KPA 1.0f

typedef struct {
    float filtered_kpa; /* magnitude x, filtered */
    float integral;     /* duty */
    uint8_t bleeding;
    float stuck_s;
    float stuck_from_kpa;
} pctl_channel;

typedef struct {
    float duty;    /* pump, 0..1 */
    uint8_t valve; /* 1: vent valve open (bleed or vent) */
} pctl_out;

void pctl_reset(pctl_channel *c);
/* One tick: setpoint and raw measurement as magnitudes (kPa); venting forces pumps off and
 * the valve open. Returns 1 when the channel looks stuck (a FAULT). */
int pctl_step(pctl_channel *c, float setpoint_kpa, float raw_kpa, uint8_t venting,
              pctl_out *out);

#endif
