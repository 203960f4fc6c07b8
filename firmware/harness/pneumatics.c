/* See pneumatics.h. */
#include "pneumatics.h"

void pn_init(pn_circuit *c, const pn_params *p) {
    c->p = *p;
    c->u = 0.0;
    c->x_kpa = 0.0;
    c->inflow_kpa_s = 0.0;
}

void pn_step(pn_circuit *c, double duty, int valve_open, double dt_s) {
    const pn_params *p = &c->p;
    c->u += (duty - c->u) * (dt_s / p->tau_motor_s);
    double head = 1.0 - c->x_kpa / p->stall_kpa;
    double dx = p->rate_kpa_s * c->u * (head > 0.0 ? head : 0.0) - c->x_kpa / p->tau_leak_s +
                c->inflow_kpa_s;
    if (valve_open) {
        dx -= c->x_kpa / p->tau_vent_s;
    }
    c->x_kpa += dx * dt_s;
    if (c->x_kpa < 0.0) { /* leaks and vents relax towards atmosphere, never past it */
        c->x_kpa = 0.0;
    }
}
