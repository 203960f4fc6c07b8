/* The pump board (ATmega328P at 16 MHz, Arduino Nano/Uno class): pins, wiring and parts in
 * docs/pump_firmware.md. This file is the board: UART, timers, ADC, PWM, valves, EEPROM,
 * watchdog. It feeds the portable core (pump_core.c: protocol and safety decisions) and the
 * control law (pump_ctrl.c) and actuates what they decide.
 *
 *   PD0/PD1  UART RX/TX, 115200 8N1 (U2X)       PB1 (D9)  OC1A: gripper pump MOSFET gate
 *   PC0 (A0) gripper pressure sensor            PB2 (D10) OC1B: vacuum pump MOSFET gate
 *   PC1 (A1) sensor vacuum sensor               PD6 (D6)  gripper vent valve (high: closed)
 *   PB5 (D13) LED: on while vented              PD7 (D7)  sensor vent valve (high: closed)
 *   PD2 (D2) test build only: pulled low hangs the main loop (the watchdog test)
 */
#include <avr/eeprom.h>
#include <avr/interrupt.h>
#include <avr/io.h>
#include <avr/sleep.h>
#include <avr/wdt.h>
#include <util/atomic.h>

#include "pump_core.h"
#include "pump_ctrl.h"
#include "pump_limits.h"
#include "pump_proto.h"

#ifndef BUILD_ID
#define BUILD_ID 0UL
#endif
#define FIRMWARE_VERSION 0x0100u /* 1.0 */
#define BAUD 115200UL
#define PWM_TOP 799u          /* Timer1 fast PWM at 16 MHz / 800 = 20 kHz (inaudible) */
#define TICK_MS 2u            /* control period */
#define TELEMETRY_MS 20u      /* 50 Hz */
#define ADC_PRESCALER ((1u << ADPS2) | (1u << ADPS1) | (1u << ADPS0)) /* 125 kHz */
#define OVERSAMPLE 4u         /* ADC conversions per channel per tick, summed */
#define ADC_TIMEOUT 4000u     /* polls of ADSC before the ADC counts as stopped (~1 ms) */
/* XGZP6847A: 0.5..4.5 V over its range at 5 V, ratiometric: a code outside 0.2..4.8 V is an
 * open (pulled down) or shorted sensor, not a pressure. Codes are 10-bit, sums of 4. */
#define CODE_MIN (41u * OVERSAMPLE)
#define CODE_MAX (983u * OVERSAMPLE)
/* 0 kPa gauge: 0.5 V on the gripper sensor (0..100 kPa), 4.5 V on the vacuum sensor
 * (-100..0 kPa); the boot zero may differ from it by 0.1 V (the part's offset tolerance) */
#define ZERO_NOMINAL_G ((uint16_t)(4096UL * OVERSAMPLE / 40UL)) /* 102.4 codes x 4 */
#define ZERO_NOMINAL_S ((uint16_t)(36864UL * OVERSAMPLE / 40UL)) /* 921.6 codes x 4 */
#define ZERO_TOLERANCE (20u * OVERSAMPLE)
#define ZERO_SETTLE_MS 100u
#define ZERO_TICKS 64u

/* MCUSR, saved before anything else runs (and the watchdog stopped: after a WDT reset it
 * stays enabled at its shortest period). */
static uint8_t reset_flags __attribute__((section(".noinit")));
void early_init(void) __attribute__((naked, used, section(".init3")));
void early_init(void) {
    reset_flags = MCUSR;
    MCUSR = 0;
    wdt_disable();
}

FUSES = {
    .low = 0xFF,      /* external crystal, slow rising power */
    .high = 0xD6,     /* SPIEN, EESAVE (the limits survive a re-flash), 512-byte boot
                         section (Optiboot), BOOTRST */
    .extended = 0xFC, /* brown-out detection at 4.3 V (a 5 V board) */
};

static pc_state core;
static pctl_channel channels[2];
static volatile uint32_t ms_now;
static volatile uint8_t rx_buf[64];
static volatile uint8_t rx_head, rx_tail;
static volatile uint8_t tx_buf[128];
static volatile uint8_t tx_head, tx_tail;
static uint16_t zero[2];
/* the tick's conversions, run by the ADC interrupt while the CPU idles */
static volatile uint16_t adc_acc[2];
static volatile uint8_t adc_count, adc_busy, adc_done;
static uint16_t tx_dropped;
/* Why FAULT latched, kept in GPIOR0 (a debugger or the simavr harness reads it; 0: none):
 * 1/2 gripper/sensor reading outside its span, 3 the ADC stopped, 4/5 gripper/sensor stuck,
 * 6 the boot zero outside its tolerance */
enum fault_cause {
    CAUSE_RANGE = 1,
    CAUSE_ADC_STOPPED = 3,
    CAUSE_STUCK = 4,
    CAUSE_ZERO = 6,
};

ISR(TIMER0_COMPA_vect) { ms_now++; }

ISR(USART_RX_vect) {
    uint8_t b = UDR0;
    uint8_t next = (uint8_t)((rx_head + 1u) % sizeof rx_buf);
    if (next != rx_tail) { /* full: the byte is lost, the CRC catches it */
        rx_buf[rx_head] = b;
        rx_head = next;
    }
}

ISR(USART_UDRE_vect) {
    if (tx_head == tx_tail) {
        UCSR0B &= (uint8_t)~(1u << UDRIE0);
        return;
    }
    UDR0 = tx_buf[tx_tail];
    tx_tail = (uint8_t)((tx_tail + 1u) % sizeof tx_buf);
}

/* OVERSAMPLE conversions of channel 0, then of channel 1; then adc_done. */
ISR(ADC_vect) {
    if (!adc_busy || adc_count >= 2u * OVERSAMPLE) {
        return; /* a conversion nobody started for this tick: never written past adc_acc */
    }
    uint8_t ch = (uint8_t)(adc_count / OVERSAMPLE);
    adc_acc[ch] += ADC;
    adc_count++;
    if (adc_count >= 2u * OVERSAMPLE) {
        adc_busy = 0;
        adc_done = 1;
        return;
    }
    ADMUX = (uint8_t)((1u << REFS0) | (adc_count / OVERSAMPLE));
    ADCSRA = (uint8_t)((1u << ADEN) | (1u << ADIE) | (1u << ADSC) | ADC_PRESCALER);
}

static void adc_start(void) {
    /* ADIF is cleared by writing it 1, with the interrupt still off: a flag left by the
     * boot's polled conversions would otherwise fire at once and shift the sequence */
    ADCSRA = (uint8_t)((1u << ADEN) | (1u << ADIF) | ADC_PRESCALER);
    adc_acc[0] = adc_acc[1] = 0;
    adc_count = 0;
    adc_done = 0;
    adc_busy = 1;
    ADMUX = (uint8_t)(1u << REFS0);
    ADCSRA = (uint8_t)((1u << ADEN) | (1u << ADIE) | (1u << ADSC) | ADC_PRESCALER);
}

static uint32_t millis(void) {
    uint32_t t;
    ATOMIC_BLOCK(ATOMIC_RESTORESTATE) { t = ms_now; }
    return t;
}

/* The core's output: a whole frame or nothing (a UART without flow control drops). */
static void uart_write(void *ctx, const uint8_t *data, uint8_t n) {
    (void)ctx;
    uint8_t used = (uint8_t)((tx_head - tx_tail + sizeof tx_buf) % sizeof tx_buf);
    if ((uint8_t)(sizeof tx_buf - 1u - used) < n) {
        tx_dropped++;
        return;
    }
    for (uint8_t i = 0; i < n; i++) {
        tx_buf[tx_head] = data[i];
        tx_head = (uint8_t)((tx_head + 1u) % sizeof tx_buf);
    }
    UCSR0B |= (1u << UDRIE0);
}

static void board_init(void) {
    /* vents open (NO valves unpowered), pumps off, before anything else */
    PORTD = (1u << PD2); /* PD2 pull-up (test hook), valves low */
    DDRD = (1u << PD6) | (1u << PD7) | (1u << PD1);
    PORTB = 0;
    DDRB = (1u << PB1) | (1u << PB2) | (1u << PB5);
    /* Timer1: fast PWM, TOP = ICR1 (mode 14), non-inverting on OC1A/OC1B, no prescaler */
    OCR1A = 0;
    OCR1B = 0;
    ICR1 = PWM_TOP;
    TCCR1A = (1u << WGM11); /* the pins join the timer when a pump runs (outputs()) */
    TCCR1B = (1u << WGM13) | (1u << WGM12) | (1u << CS10);
    /* Timer0: CTC at 1 kHz (16 MHz / 64 / 250) */
    TCCR0A = (1u << WGM01);
    OCR0A = 249;
    TCCR0B = (1u << CS01) | (1u << CS00);
    TIMSK0 = (1u << OCIE0A);
    /* UART 115200 8N1, double speed */
    UCSR0A = (1u << U2X0);
    UBRR0 = (uint16_t)(F_CPU / (8UL * BAUD) - 1UL);
    UCSR0C = (1u << UCSZ01) | (1u << UCSZ00);
    UCSR0B = (1u << RXEN0) | (1u << TXEN0) | (1u << RXCIE0);
    /* ADC: AVCC reference (ratiometric with the sensors' 5 V), 125 kHz clock */
    ADCSRA = (uint8_t)((1u << ADEN) | ADC_PRESCALER);
    DIDR0 = (1u << ADC0D) | (1u << ADC1D);
}

/* Sum of OVERSAMPLE conversions of channel ch; 0xFFFF when the ADC stopped converting. */
static uint16_t adc_sum(uint8_t ch) {
    uint16_t sum = 0;
    ADMUX = (uint8_t)((1u << REFS0) | ch);
    for (uint8_t i = 0; i < OVERSAMPLE; i++) {
        ADCSRA = (uint8_t)((1u << ADEN) | (1u << ADIF) | (1u << ADSC) | ADC_PRESCALER);
        uint16_t polls = 0;
        while (ADCSRA & (1u << ADSC)) {
            if (++polls > ADC_TIMEOUT) {
                return 0xFFFFu;
            }
        }
        sum += ADC;
    }
    return sum;
}

static void outputs(const pctl_out out[2]) {
    uint16_t a = (uint16_t)(out[0].duty * (float)PWM_TOP + 0.5f);
    uint16_t b = (uint16_t)(out[1].duty * (float)PWM_TOP + 0.5f);
    OCR1A = a;
    OCR1B = b;
    /* fast PWM still pulses for one timer clock at OCR = 0: an off pump is disconnected from
     * the timer, its pin held low by PORTB */
    uint8_t com = 0;
    if (a) {
        com |= (1u << COM1A1);
    }
    if (b) {
        com |= (1u << COM1B1);
    }
    TCCR1A = (uint8_t)(com | (1u << WGM11));
    uint8_t d = PORTD & (uint8_t)~((1u << PD6) | (1u << PD7));
    if (!out[0].valve) {
        d |= (1u << PD6); /* energised: closed */
    }
    if (!out[1].valve) {
        d |= (1u << PD7);
    }
    PORTD = d;
    if (core.venting) {
        PORTB |= (1u << PB5);
    } else {
        PORTB &= (uint8_t)~(1u << PB5);
    }
}

static void vent_outputs(void) {
    static const pctl_out vented[2] = {{0.0f, 1}, {0.0f, 1}};
    outputs(vented);
}

/* 0.01 kPa from a sum of codes: 4 x 819.2 codes per 100 kPa on both sensors */
static int16_t to_counts(uint16_t sum, uint16_t zero_sum) {
    /* x 100000 / 32768 as a shift (floor): a 32-bit division is ~700 cycles on the AVR */
    int32_t p = (((int32_t)sum - (int32_t)zero_sum) * 100000L) >> 15;
    return (int16_t)(p > 32767 ? 32767 : (p < -32768 ? -32768 : p));
}

static void service_uart(void) {
    while (rx_tail != rx_head) {
        uint8_t b = rx_buf[rx_tail];
        rx_tail = (uint8_t)((rx_tail + 1u) % sizeof rx_buf);
        pc_rx_byte(&core, b, millis());
    }
}

/* Zero both sensors with the vents open: a failure leaves the nominal zero and a FAULT. */
static uint8_t zero_sensors(void) {
    uint32_t start = millis();
    while (millis() - start < ZERO_SETTLE_MS) {
        wdt_reset();
    }
    uint32_t acc[2] = {0, 0};
    uint8_t ok = 1;
    for (uint8_t i = 0; i < ZERO_TICKS; i++) {
        uint32_t t = millis();
        while (millis() - t < TICK_MS) {
            wdt_reset();
        }
        for (uint8_t c = 0; c < 2; c++) {
            uint16_t s = adc_sum(c);
            if (s == 0xFFFFu || s < CODE_MIN || s > CODE_MAX) {
                ok = 0;
            }
            acc[c] += s;
        }
    }
    static const uint16_t nominal[2] = {ZERO_NOMINAL_G, ZERO_NOMINAL_S};
    for (uint8_t c = 0; c < 2; c++) {
        uint16_t z = (uint16_t)(acc[c] / ZERO_TICKS);
        int16_t off = (int16_t)(z - nominal[c]);
        if (!ok || off > (int16_t)ZERO_TOLERANCE || off < -(int16_t)ZERO_TOLERANCE) {
            ok = 0;
            zero[c] = nominal[c];
        } else {
            zero[c] = z;
        }
    }
    return ok;
}

/* sums: the tick's conversions per channel, 0xFFFF when the ADC did not finish them */
static void control_tick(uint32_t now, const uint16_t sums[2]) {
    int16_t raw[2];
    int16_t filtered[2];
    enum pc_sensor verdict = PC_SENSOR_OK;
    pctl_out out[2];
    for (uint8_t c = 0; c < 2; c++) {
        uint16_t s = sums[c];
        if (s == 0xFFFFu || s < CODE_MIN || s > CODE_MAX) {
            verdict = PC_SENSOR_FAULT; /* no conversion, or a rail: not a pressure */
            if (!GPIOR0) {
                GPIOR0 = s == 0xFFFFu ? CAUSE_ADC_STOPPED : (uint8_t)(CAUSE_RANGE + c);
            }
            s = s == 0xFFFFu || s > CODE_MAX ? 0x3FFu * OVERSAMPLE : 0;
        }
        raw[c] = to_counts(s, zero[c]);
    }
    for (uint8_t c = 0; c < 2; c++) {
        float sign = c == 0 ? 0.01f : -0.01f; /* counts -> magnitude kPa */
        float sp = (float)core.setpoint[c] * sign;
        if (pctl_step(&channels[c], sp, (float)raw[c] * sign, core.venting, &out[c])) {
            pc_fault(&core); /* stuck: a sensor that does not follow its pump */
            if (!GPIOR0) {
                GPIOR0 = (uint8_t)(CAUSE_STUCK + c);
            }
        }
        float f = channels[c].filtered_kpa * (c == 0 ? 100.0f : -100.0f); /* kPa -> counts */
        filtered[c] = (int16_t)(f > 32767.0f ? 32767 : (f < -32768.0f ? -32768 : f));
    }
    if (verdict != PC_SENSOR_OK) { /* telemetry reports the rail, saturated */
        filtered[0] = raw[0];
        filtered[1] = raw[1];
    }
    pc_tick(&core, now, raw, filtered, verdict);
    if (core.venting) {
        vent_outputs();
    } else {
        outputs(out);
    }
}

int main(void) {
    board_init();
    vent_outputs();
    sei();
    uint8_t record[PL_RECORD_BYTES];
    eeprom_read_block(record, (const void *)0, sizeof record);
    pc_limits lim;
    uint8_t stored = (uint8_t)pl_load(record, &lim);
    wdt_enable(WDTO_120MS);
    uint8_t zeroed = zero_sensors();
    pc_identity id = {FIRMWARE_VERSION, BUILD_ID, (uint8_t)(reset_flags & 0x0Fu),
                      (uint8_t)!stored};
    uint32_t now = millis();
    pc_init(&core, &lim, &id, now, uart_write, 0);
    GPIOR0 = 0;
    if (!zeroed) {
        pc_fault(&core);
        GPIOR0 = CAUSE_ZERO;
    }
    for (uint8_t c = 0; c < 2; c++) {
        channels[c].filtered_kpa = 0.0f;
        pctl_reset(&channels[c]);
    }
    uint32_t next_tick = now, next_telemetry = now, adc_started = now;
    for (;;) {
        wdt_reset();
#ifdef PUMP_TEST_HOOKS
        if (!(PIND & (1u << PD2))) {
            for (;;) { /* a hung main loop: only the watchdog gets out of here */
            }
        }
#endif
        service_uart();
        now = millis();
        if (adc_done) { /* the conversions started at the tick: control on them */
            adc_done = 0;
            uint16_t sums[2] = {adc_acc[0], adc_acc[1]};
            control_tick(now, sums);
        }
        if ((int32_t)(now - next_tick) >= 0) {
            if (!adc_busy) {
                adc_start();
                adc_started = now;
            } else if (now - adc_started >= 2u * TICK_MS) {
                /* conversions started two ticks ago never finished: the ADC stopped */
                static const uint16_t stopped[2] = {0xFFFFu, 0xFFFFu};
                control_tick(now, stopped);
                adc_start();
                adc_started = now;
            } /* else: a late tick's conversions are still running; this slot is skipped */
            next_tick += TICK_MS;
            if ((int32_t)(now - next_tick) >= 0) { /* fell behind: skip, never bunch */
                next_tick = now + TICK_MS;
            }
        }
        if ((int32_t)(now - next_telemetry) >= 0) {
            pc_send_telemetry(&core, now);
            next_telemetry += TELEMETRY_MS;
            if ((int32_t)(now - next_telemetry) >= 0) {
                next_telemetry = now + TELEMETRY_MS;
            }
        }
        /* idle until the next interrupt (the 1 kHz tick at the latest): nothing to do before */
        set_sleep_mode(SLEEP_MODE_IDLE);
        cli();
        if (rx_head == rx_tail && !adc_done) {
            sleep_enable();
            sei();
            sleep_cpu();
            sleep_disable();
        }
        sei();
    }
}
