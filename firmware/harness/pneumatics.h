/* The pneumatic model of the pump board's two circuits (the simavr harness's plant).
 * Per circuit, in magnitude form (x = gauge pressure for the gripper, -gauge for the vacuum):
 *   motor:  du/dt = (duty - u) / tau_motor             (the pump's spin-up)
 *   dx/dt = rate * u * (1 - x / stall)                  (pump flow against its head)
 *         - x / tau_leak                                (fittings, the finger's porosity)
 *         - valve_open * x / tau_vent                   (the normally-open vent valve)
 *         + inflow                                      (an external source: a squeezed line)
 * integrated with explicit Euler at the harness's step (0.25 ms << every time constant). */
#ifndef PNEUMATICS_H
#define PNEUMATICS_H

typedef struct {
    double rate_kpa_s;   /* pressure rise rate at full duty from 0 kPa into the volume */
    double stall_kpa;    /* the pump's dead-head pressure (magnitude) */
    double tau_motor_s;  /* pump spin-up */
    double tau_leak_s;   /* leak time constant of the closed circuit */
    double tau_vent_s;   /* vent valve open */
} pn_params;

typedef struct {
    pn_params p;
    double u;         /* pump effective duty */
    double x_kpa;     /* magnitude */
    double inflow_kpa_s;
} pn_circuit;

void pn_init(pn_circuit *c, const pn_params *p);
void pn_step(pn_circuit *c, double duty, int valve_open, double dt_s);

#endif
