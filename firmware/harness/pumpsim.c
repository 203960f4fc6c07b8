/* pumpsim: the pump board's firmware (the real ELF) in simavr, in real time, its UART on a
 * pseudo-terminal, its pins closed through the pneumatic model of the two circuits.
 *
 *   pumpsim ELF [--seed N] [--eeprom FILE] [--fast] [--status-ms MS] [--noise-kpa K]
 *           [--gripper RATE,STALL,TAU_MOTOR,TAU_LEAK,TAU_VENT] [--sensor (the same five)]
 *
 * stdout, one line each: "pty PATH" once, then every --status-ms of simulated time
 *   "s T_MS GRIPPER_KPA SENSOR_KPA GRIPPER_SP_KPA SENSOR_SP_KPA DUTY_G DUTY_S VALVE_G VALVE_S
 *    FLAGS RESETS LAG_MS FAULT_CAUSE HANG"
 * (true pressures; the setpoints and flags of the newest TELEMETRY the firmware sent; the
 * valves 1 = open; resets: MCU resets so far; lag: the wall time this process was stalled
 * for beyond 20 ms at a time, in all (simulated time stopped for it: it is not caught up);
 * the firmware's FAULT cause, GPIOR0, see main.c; hang: PD2 held low now).
 * stdin, one command a line: "hang 1|0" (PD2 low: the test build hangs its main loop),
 * "inflow g|s KPA_PER_S" (an external source into a circuit), "sensor g|s ok|open|short"
 * (the sensor's output wire), "quit". Exits when stdin closes.
 *
 * Pins read: OCR1A/OCR1B against ICR1 (the PWM duty on PB1/PB2, only while COM1x1 and the
 * pin's DDR are set), PORTD6/7 with DDRD (the valve MOSFETs). Pins driven: ADC0/ADC1 in mV
 * (XGZP6847A: 0.5 V + 40 mV/kPa for the gripper's 0..100 kPa part, 4.5 V + 40 mV/kPa for the
 * sensor's -100..0 kPa part, clipped at the part's 0.1/4.9 V output limits). */
#define _GNU_SOURCE
#include <errno.h>
#include <fcntl.h>
#include <math.h>
#include <poll.h>
#include <pty.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <termios.h>
#include <time.h>
#include <unistd.h>

#include <avr_adc.h>
#include <avr_eeprom.h>
#include <avr_ioport.h>
#include <avr_uart.h>
#include <sim_avr.h>
#include <sim_elf.h>

#include "../pump/pump_proto.h"
#include "pneumatics.h"

#define F_CPU 16000000.0
#define STEP_CYCLES 4000u /* model step: 0.25 ms */
#define MAX_BEHIND_S 0.02 /* simulated time catches up with the wall by at most this */
/* ATmega328P data-space addresses */
#define A_PIND 0x29
#define A_DDRD 0x2A
#define A_PORTD 0x2B
#define A_DDRB 0x24
#define A_MCUSR 0x54
#define A_GPIOR0 0x3E
#define A_TCCR1A 0x80
#define A_ICR1L 0x86
#define A_OCR1AL 0x88
#define A_OCR1BL 0x8A

static avr_t *avr;
static int pty_master = -1;
static uint8_t to_mcu[4096];
static unsigned to_mcu_head, to_mcu_len;
static int uart_xon = 1;
static pn_circuit circuit[2];
static int sensor_mode[2]; /* 0 ok, 1 open (0 V), 2 short (5 V) */
static double offset_v[2], noise_kpa = 0.1;
static int hang;
static unsigned resets;
/* the MCU's frames, decoded as the host would, for the setpoints and flags */
static uint8_t sniff[PP_MAX_ENCODED_BYTES + 1];
static unsigned sniff_len;
static int sniff_overflow;
static double sp_kpa[2];
static unsigned flags;
static uint64_t rng_state = 88172645463325252ull;

static double uniform(void) {
    rng_state ^= rng_state << 13;
    rng_state ^= rng_state >> 7;
    rng_state ^= rng_state << 17;
    return (double)(rng_state >> 11) * (1.0 / 9007199254740992.0);
}

static double gauss(void) {
    double u = uniform(), v = uniform();
    return sqrt(-2.0 * log(u > 1e-300 ? u : 1e-300)) * cos(2.0 * M_PI * v);
}

static void sniff_byte(uint8_t b) {
    if (b != 0) {
        if (sniff_len >= PP_MAX_ENCODED_BYTES) {
            sniff_overflow = 1;
        } else {
            sniff[sniff_len++] = b;
        }
        return;
    }
    pp_frame f;
    if (!sniff_overflow && sniff_len &&
        pp_decode(sniff, sniff_len, PP_SIDE_HOST, &f) == PP_OK && f.type == PP_TELEMETRY) {
        sp_kpa[0] = (int16_t)pp_get_u16(f.payload + 8) * 0.01;
        sp_kpa[1] = (int16_t)pp_get_u16(f.payload + 10) * 0.01;
        flags = pp_get_u16(f.payload + 12);
    }
    sniff_len = 0;
    sniff_overflow = 0;
}

static void uart_out(struct avr_irq_t *irq, uint32_t value, void *param) {
    (void)irq;
    (void)param;
    uint8_t b = (uint8_t)value;
    sniff_byte(b);
    if (write(pty_master, &b, 1) != 1) {
        /* the host does not drain: the byte is lost, like a UART without flow control */
    }
}

static void uart_xon_cb(struct avr_irq_t *irq, uint32_t value, void *param) {
    (void)irq;
    (void)value;
    (void)param;
    uart_xon = 1;
}

static void uart_xoff_cb(struct avr_irq_t *irq, uint32_t value, void *param) {
    (void)irq;
    (void)value;
    (void)param;
    uart_xon = 0;
}

static void feed_uart(void) {
    if (to_mcu_len < sizeof to_mcu / 2) {
        uint8_t buf[256];
        ssize_t n = read(pty_master, buf, sizeof buf);
        for (ssize_t i = 0; i < n; i++) {
            to_mcu[(to_mcu_head + to_mcu_len++) % sizeof to_mcu] = buf[i];
        }
    }
    avr_irq_t *in = avr_io_getirq(avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_INPUT);
    while (to_mcu_len && uart_xon) {
        uint8_t b = to_mcu[to_mcu_head];
        to_mcu_head = (to_mcu_head + 1) % sizeof to_mcu;
        to_mcu_len--;
        avr_raise_irq(in, b);
    }
}

static double pwm_duty(unsigned ocr_addr, unsigned com_bit, unsigned pin) {
    uint16_t top = (uint16_t)(avr->data[A_ICR1L] | (avr->data[A_ICR1L + 1] << 8));
    uint16_t ocr = (uint16_t)(avr->data[ocr_addr] | (avr->data[ocr_addr + 1] << 8));
    if (!(avr->data[A_TCCR1A] & (1u << com_bit)) || !(avr->data[A_DDRB] & (1u << pin)) || !top) {
        return 0.0; /* pin not driven by the timer: the gate's pull-down holds it off */
    }
    double d = (double)ocr / (double)top;
    return d > 1.0 ? 1.0 : d;
}

static int valve_open(unsigned pin) {
    /* NO valve: open unless the pin drives its MOSFET high */
    return !((avr->data[A_DDRD] & (1u << pin)) && (avr->data[A_PORTD] & (1u << pin)));
}

static void drive_adc(void) {
    for (int c = 0; c < 2; c++) {
        double p = c == 0 ? circuit[0].x_kpa : -circuit[1].x_kpa; /* gauge */
        double v = (c == 0 ? 0.5 : 4.5) + 0.04 * (p + noise_kpa * gauss()) + offset_v[c];
        v = v < 0.1 ? 0.1 : (v > 4.9 ? 4.9 : v);
        if (sensor_mode[c] == 1) {
            v = 0.0; /* open: the input's pull-down */
        } else if (sensor_mode[c] == 2) {
            v = 5.0;
        }
        avr_raise_irq(avr_io_getirq(avr, AVR_IOCTL_ADC_GETIRQ, ADC_IRQ_ADC0 + c),
                      (uint32_t)lround(v * 1000.0));
    }
}

static void set_pd2(void) {
    avr_irq_t *pin = avr_io_getirq(avr, AVR_IOCTL_IOPORT_GETIRQ('D'), 2);
    avr_raise_irq(pin, hang ? 0 : 1);
}

static void command(char *line) {
    char a[16] = "", b[16] = "";
    double v = 0.0;
    if (sscanf(line, "hang %d", &hang) == 1) {
        set_pd2();
    } else if (sscanf(line, "inflow %15s %lf", a, &v) == 2) {
        circuit[a[0] == 's'].inflow_kpa_s = v;
    } else if (sscanf(line, "sensor %15s %15s", a, b) == 2) {
        sensor_mode[a[0] == 's'] = b[0] == 'o' ? 1 : (b[0] == 's' ? 2 : 0);
    } else if (strncmp(line, "quit", 4) == 0) {
        exit(0);
    } else {
        fprintf(stderr, "pumpsim: unknown command: %s", line);
    }
}

static void read_stdin(void) {
    static char line[256];
    static unsigned len;
    struct pollfd p = {0, POLLIN, 0};
    while (poll(&p, 1, 0) > 0) {
        char c;
        ssize_t n = read(0, &c, 1);
        if (n <= 0) {
            exit(0); /* the parent went away */
        }
        if (c == '\n' || len == sizeof line - 2) {
            line[len++] = '\n';
            line[len] = 0;
            command(line);
            len = 0;
        } else {
            line[len++] = c;
        }
    }
}

/* simavr's own sleep (while the MCU idles) would pace the simulation in relative steps that a
 * loaded machine stretches without ever catching up: the harness keeps real time itself,
 * against an absolute schedule (below). */
static void no_sleep(avr_t *a, avr_cycle_count_t how_long) {
    (void)a;
    (void)how_long;
}

static double wall_s(void) {
    struct timespec t;
    clock_gettime(CLOCK_MONOTONIC, &t);
    return (double)t.tv_sec + 1e-9 * (double)t.tv_nsec;
}

static int parse5(const char *s, pn_params *p) {
    return sscanf(s, "%lf,%lf,%lf,%lf,%lf", &p->rate_kpa_s, &p->stall_kpa, &p->tau_motor_s,
                  &p->tau_leak_s, &p->tau_vent_s) == 5;
}

int main(int argc, char **argv) {
    const char *elf = 0, *eeprom = 0;
    int fast = 0;
    unsigned status_ms = 10, seed = 1;
    /* ZR520-class 12 V diaphragm pumps into the finger (gripper) and the film cavity */
    pn_params pg = {120.0, 80.0, 0.03, 30.0, 0.05}, ps = {60.0, 60.0, 0.03, 10.0, 0.05};
    for (int i = 1; i < argc; i++) {
        if (!strcmp(argv[i], "--seed") && i + 1 < argc) {
            seed = (unsigned)atoi(argv[++i]);
        } else if (!strcmp(argv[i], "--eeprom") && i + 1 < argc) {
            eeprom = argv[++i];
        } else if (!strcmp(argv[i], "--fast")) {
            fast = 1;
        } else if (!strcmp(argv[i], "--status-ms") && i + 1 < argc) {
            status_ms = (unsigned)atoi(argv[++i]);
        } else if (!strcmp(argv[i], "--noise-kpa") && i + 1 < argc) {
            noise_kpa = atof(argv[++i]);
        } else if (!strcmp(argv[i], "--gripper") && i + 1 < argc && parse5(argv[i + 1], &pg)) {
            i++;
        } else if (!strcmp(argv[i], "--sensor") && i + 1 < argc && parse5(argv[i + 1], &ps)) {
            i++;
        } else if (argv[i][0] != '-' && !elf) {
            elf = argv[i];
        } else {
            fprintf(stderr, "pumpsim: bad argument %s\n", argv[i]);
            return 2;
        }
    }
    if (!elf || !status_ms) {
        fprintf(stderr, "usage: pumpsim ELF [options] (see the source's header)\n");
        return 2;
    }
    /* our lines go to the original stdout; whatever simavr prints goes to stderr */
    FILE *out = fdopen(dup(1), "w");
    dup2(2, 1);
    if (!out) {
        perror("pumpsim: stdout");
        return 1;
    }
    rng_state ^= (uint64_t)seed * 0x9E3779B97F4A7C15ull;
    for (int c = 0; c < 2; c++) {
        offset_v[c] = 0.04 * (uniform() - 0.5); /* the part's zero offset: the boot zeroes it */
    }
    pn_init(&circuit[0], &pg);
    pn_init(&circuit[1], &ps);
    elf_firmware_t fw;
    memset(&fw, 0, sizeof fw);
    if (elf_read_firmware(elf, &fw) != 0) {
        fprintf(stderr, "pumpsim: cannot read %s\n", elf);
        return 1;
    }
    avr = avr_make_mcu_by_name("atmega328p");
    if (!avr) {
        fprintf(stderr, "pumpsim: simavr has no atmega328p\n");
        return 1;
    }
    avr_init(avr);
    avr->log = LOG_NONE;
    avr->sleep = no_sleep;
    avr_load_firmware(avr, &fw);
    avr->frequency = (uint32_t)F_CPU;
    avr->vcc = avr->avcc = avr->aref = 5000;
    if (eeprom) {
        uint8_t data[1024];
        FILE *f = fopen(eeprom, "rb");
        size_t n = f ? fread(data, 1, sizeof data, f) : 0;
        if (f) {
            fclose(f);
        }
        if (!n) {
            fprintf(stderr, "pumpsim: cannot read %s\n", eeprom);
            return 1;
        }
        avr_eeprom_desc_t d = {.ee = data, .offset = 0, .size = (uint32_t)n};
        avr_ioctl(avr, AVR_IOCTL_EEPROM_SET, &d);
    }
    avr->data[A_MCUSR] |= 1u; /* PORF: this start is a power-on */
    uint32_t uflags = 0;
    avr_ioctl(avr, AVR_IOCTL_UART_SET_FLAGS('0'), &uflags); /* no stdio echo, no poll sleep */
    avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_OUTPUT),
                            uart_out, 0);
    avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_OUT_XON),
                            uart_xon_cb, 0);
    avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_OUT_XOFF),
                            uart_xoff_cb, 0);
    int slave = -1;
    char path[256];
    struct termios tio;
    if (openpty(&pty_master, &slave, path, 0, 0) != 0) {
        perror("pumpsim: openpty");
        return 1;
    }
    tcgetattr(slave, &tio);
    cfmakeraw(&tio);
    tcsetattr(slave, TCSANOW, &tio);
    /* the slave stays open here too: the master never sees EIO while no host is connected */
    fcntl(pty_master, F_SETFL, fcntl(pty_master, F_GETFL) | O_NONBLOCK);
    fprintf(out, "pty %s\n", path);
    fflush(out);
    set_pd2();
    drive_adc();
    double t0 = wall_s(), lag_s = 0.0;
    uint64_t sim_cycles = 0, last_cycle = 0, next_step = STEP_CYCLES;
    unsigned io_steps = 0;
    uint64_t status_cycles = (uint64_t)status_ms * 16000u, next_status = status_cycles;
    for (;;) {
        for (int i = 0; i < 64; i++) {
            int state = avr_run(avr);
            if (state == cpu_Done || state == cpu_Crashed) {
                fprintf(stderr, "pumpsim: the MCU stopped (state %d)\n", state);
                return 1;
            }
            if (avr->pc == 0) { /* the reset vector: only a reset (the watchdog) runs it */
                resets++;
                set_pd2(); /* the reset cleared the port: the wire's level again */
            }
        }
        uint64_t c = avr->cycle;
        if (c < last_cycle) { /* a simavr whose avr_reset restarts the cycle count */
            last_cycle = 0;
        }
        sim_cycles += c - last_cycle;
        last_cycle = c;
        while (sim_cycles >= next_step) {
            next_step += STEP_CYCLES;
            double dt = STEP_CYCLES / F_CPU;
            pn_step(&circuit[0], pwm_duty(A_OCR1AL, 7, 1), valve_open(6), dt);
            pn_step(&circuit[1], pwm_duty(A_OCR1BL, 5, 2), valve_open(7), dt);
            drive_adc();
            if (++io_steps % 4u == 0) { /* the host and stdin every 1 ms: fewer syscalls */
                feed_uart();
                read_stdin();
            }
            if (!fast && io_steps % 4u == 0) {
                double ahead = sim_cycles / F_CPU - (wall_s() - t0);
                if (ahead > 0.002) { /* at most 2 ms ahead of the wall: ~500 sleeps a second */
                    struct timespec t = {0, (long)(ahead * 1e9)};
                    nanosleep(&t, 0);
                } else if (-ahead > MAX_BEHIND_S) {
                    /* this process was stalled: the MCU's time stops with it (a gap in its
                     * telemetry) rather than racing to catch up, which would compress the
                     * host's heartbeats into a host timeout */
                    t0 += -ahead - MAX_BEHIND_S;
                    lag_s += -ahead - MAX_BEHIND_S;
                }
            }
        }
        if (sim_cycles >= next_status) {
            next_status += status_cycles;
            fprintf(out, "s %.1f %.4f %.4f %.2f %.2f %.3f %.3f %d %d %u %u %.1f %u %d\n",
                   sim_cycles / 16000.0, circuit[0].x_kpa, -circuit[1].x_kpa, sp_kpa[0],
                   sp_kpa[1], circuit[0].u, circuit[1].u, valve_open(6), valve_open(7), flags,
                   resets, lag_s * 1e3, avr->data[A_GPIOR0], hang);
            fflush(out);
        }
    }
}
