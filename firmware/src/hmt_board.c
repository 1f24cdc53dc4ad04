/* hmt board firmware for the ATmega2560 (Arduino Mega 2560), 16 MHz.
 *
 * Between the RC receiver, the steering servo and the speed controller (ESC/VESC), and the host over
 * USB serial (115200 8N1) with the framed protocol of docs/protocol.md.
 *
 * Pins (Arduino Mega names; docs/deploy.md has the wiring):
 *   receiver steering  -> D49 (PL0, ICP4: Timer4 input capture, 0.5 us)
 *   receiver throttle  -> D48 (PL1, ICP5: Timer5 input capture, 0.5 us)
 *   receiver aux / mode switch channel -> D2 (PE4, INT4, timed with Timer5)
 *   receiver intent channel (a 3-position switch or a momentary lever) -> D3 (PE5, INT5, timed with Timer5)
 *   steering servo     <- D11 (PB5, OC1A)   ESC <- D12 (PB6, OC1B): Timer1 fast PWM, 50 Hz, 0.5 us steps
 *   status LED         <- D13 (PB7): lit while the command fail-safe holds the throttle at neutral
 *
 * Modes: manual and recording pass the receiver through; autonomous outputs the host's COMMANDs.
 * Fail-safes:
 *   - after every reset the board is in manual, with no session (a HELLO starts one, again in manual);
 *   - a mode changes only on a host MODE_REQUEST, and the board acknowledges it (MODE_ACK) or refuses;
 *     autonomous is refused while the transmitter's throttle is off neutral or the receiver is silent;
 *   - COMMANDs carry the mode: one whose mode is not the board's is ignored (counted as rejected);
 *   - autonomous, no valid COMMAND for 250 ms: neutral throttle, the steering held at the last command
 *     (centred if there was none); the LED is lit until the next valid COMMAND;
 *   - autonomous, the transmitter's throttle more than 100 us off neutral: both channels follow the
 *     receiver from the next output pulse on, for as long as it stays off neutral;
 *   - no receiver pulse for 100 ms in manual: neutral throttle, steering centred;
 *   - packets that fail COBS, length or CRC, or whose sequence number is not newer than the last
 *     accepted one (replayed, out of order), are dropped and counted (STATUS counters);
 *   - the AVR watchdog (500 ms) resets a hung board (-> manual).
 */
#include <avr/interrupt.h>
#include <avr/io.h>
#include <avr/sleep.h>
#include <avr/wdt.h>
#include <stdint.h>
#include <string.h>
#include <util/atomic.h>
#include <util/crc16.h>

#include "protocol.h"

/* ---- time: Timer0, 1 kHz tick, 4 us resolution ------------------------------------------------ */
static volatile uint32_t ms_count;

ISR(TIMER0_COMPA_vect) { ms_count++; }

static uint32_t now_us(void)
{
    uint32_t ms;
    uint8_t t;
    ATOMIC_BLOCK(ATOMIC_RESTORESTATE)
    {
        ms = ms_count;
        t = TCNT0;
        if (TIFR0 & (1 << OCF0A)) { /* the tick is pending: the counter wrapped */
            t = TCNT0;
            ms++;
        }
    }
    return ms * 1000UL + (uint32_t)t * 4;
}

/* ---- the receiver: input capture on Timer4 / Timer5, INT4 / INT5 for the aux / intent channels -- */
#define CH_STEER 0
#define CH_THR 1
#define CH_AUX 2
#define CH_INTENT 3
static volatile uint16_t rc_rise[4];
static volatile uint16_t rc_us[4];
static volatile uint32_t rc_ms[4];
static volatile uint8_t rc_seen;

static inline void rc_width(uint8_t ch, uint16_t ticks)
{
    uint16_t us = (ticks + 1) >> 1; /* 0.5 us ticks */
    if (us >= PULSE_MIN_US && us <= PULSE_MAX_US) {
        rc_us[ch] = us;
        rc_ms[ch] = ms_count;
        rc_seen |= (uint8_t)(1 << ch);
    }
}

ISR(TIMER4_CAPT_vect)
{
    uint16_t t = ICR4;
    if (TCCR4B & (1 << ICES4)) { /* rising edge: the pulse starts; now wait for the falling one */
        rc_rise[CH_STEER] = t;
        TCCR4B &= (uint8_t)~(1 << ICES4);
    } else {
        rc_width(CH_STEER, (uint16_t)(t - rc_rise[CH_STEER]));
        TCCR4B |= (1 << ICES4);
    }
    TIFR4 = (1 << ICF4); /* changing the edge may set the flag */
}

ISR(TIMER5_CAPT_vect)
{
    uint16_t t = ICR5;
    if (TCCR5B & (1 << ICES5)) {
        rc_rise[CH_THR] = t;
        TCCR5B &= (uint8_t)~(1 << ICES5);
    } else {
        rc_width(CH_THR, (uint16_t)(t - rc_rise[CH_THR]));
        TCCR5B |= (1 << ICES5);
    }
    TIFR5 = (1 << ICF5);
}

ISR(INT4_vect)
{
    uint16_t t = TCNT5;
    if (PINE & (1 << PE4))
        rc_rise[CH_AUX] = t;
    else
        rc_width(CH_AUX, (uint16_t)(t - rc_rise[CH_AUX]));
}

ISR(INT5_vect) /* the intent channel: as the aux channel, on its own pin */
{
    uint16_t t = TCNT5;
    if (PINE & (1 << PE5))
        rc_rise[CH_INTENT] = t;
    else
        rc_width(CH_INTENT, (uint16_t)(t - rc_rise[CH_INTENT]));
}

/* ---- serial: interrupt-driven rings --------------------------------------------------------- */
static uint8_t rx_ring[256];
static volatile uint8_t rx_head, rx_tail;
static uint8_t tx_ring[256];
static volatile uint8_t tx_head, tx_tail;
static uint16_t rx_overrun;

ISR(USART0_RX_vect)
{
    uint8_t b = UDR0;
    uint8_t next = (uint8_t)(rx_head + 1);
    if (next == rx_tail) {
        rx_overrun++;
        return;
    }
    rx_ring[rx_head] = b;
    rx_head = next;
}

ISR(USART0_UDRE_vect)
{
    if (tx_head != tx_tail)
        UDR0 = tx_ring[tx_tail++];
    else
        UCSR0B &= (uint8_t)~(1 << UDRIE0);
}

static uint8_t tx_free(void) { return (uint8_t)(tx_tail - tx_head - 1); }

/* ---- packets -------------------------------------------------------------------------------- */
static uint16_t crc16(const uint8_t *p, uint8_t n)
{
    uint16_t crc = 0xFFFF;
    while (n--)
        crc = _crc_xmodem_update(crc, *p++);
    return crc;
}

static uint16_t tx_seq;

/* COBS-encode `n` bytes into the TX ring with the 0x00 delimiter; drops the packet if it does not fit */
static void send_raw(const uint8_t *p, uint8_t n)
{
    if (tx_free() < (uint8_t)(n + 3))
        return;
    uint8_t head = tx_head;
    uint8_t code_at = head++;
    uint8_t code = 1;
    for (uint8_t i = 0; i < n; i++) {
        if (p[i] == 0) {
            tx_ring[code_at] = code;
            code_at = head++;
            code = 1;
        } else {
            tx_ring[head++] = p[i];
            if (++code == 0xFF) {
                tx_ring[code_at] = code;
                code_at = head++;
                code = 1;
            }
        }
    }
    tx_ring[code_at] = code;
    tx_ring[head++] = 0;
    ATOMIC_BLOCK(ATOMIC_RESTORESTATE)
    {
        tx_head = head;
        UCSR0B |= (1 << UDRIE0);
    }
}

static uint8_t pkt[MAX_PACKET + 2];
static uint8_t pkt_n;

static void pkt_begin(uint8_t type)
{
    pkt[0] = type;
    pkt[1] = (uint8_t)tx_seq;
    pkt[2] = (uint8_t)(tx_seq >> 8);
    tx_seq++;
    pkt_n = 3;
}
static void put8(uint8_t v) { pkt[pkt_n++] = v; }
static void put16(uint16_t v)
{
    put8((uint8_t)v);
    put8((uint8_t)(v >> 8));
}
static void put32(uint32_t v)
{
    put16((uint16_t)v);
    put16((uint16_t)(v >> 16));
}
static void pkt_send(void)
{
    put16(crc16(pkt, pkt_n));
    send_raw(pkt, pkt_n);
}

/* ---- state ---------------------------------------------------------------------------------- */
static uint8_t mode = MODE_MANUAL;
static uint8_t session; /* a HELLO of our protocol version arrived since the reset */
static uint8_t reset_cause;
static uint16_t last_seq;
static uint16_t last_cmd_seq;
static uint8_t cmd_valid;
static uint16_t cmd_steer = DEFAULT_CENTER_US, cmd_thr = DEFAULT_NEUTRAL_US;
static uint16_t neutral_us = DEFAULT_NEUTRAL_US, center_us = DEFAULT_CENTER_US;
static uint32_t last_cmd_us, last_host_us;
static uint16_t out_steer = DEFAULT_CENTER_US, out_thr = DEFAULT_NEUTRAL_US;
static uint8_t flags;
static uint16_t n_ok, n_bad_crc, n_bad_frame, n_stale, n_rejected;

static uint16_t get16(const uint8_t *p) { return (uint16_t)(p[0] | ((uint16_t)p[1] << 8)); }

static void send_hello(uint8_t type)
{
    pkt_begin(type);
    put8(PROTOCOL_VERSION);
    put8(FW_MAJOR);
    put8(FW_MINOR);
    put8(FW_PATCH);
    put32(BOARD_ID);
    put8(mode);
    put8(reset_cause);
    pkt_send();
}

static void send_status(void)
{
    uint16_t s, t, a, i;
    ATOMIC_BLOCK(ATOMIC_RESTORESTATE)
    {
        s = rc_us[CH_STEER];
        t = rc_us[CH_THR];
        a = rc_us[CH_AUX];
        i = rc_us[CH_INTENT];
    }
    pkt_begin(PKT_STATUS);
    put8(mode);
    put8(flags);
    put16((flags & FLAG_RC_LOST) ? 0 : s);
    put16((flags & FLAG_RC_LOST) ? 0 : t);
    put16(a);
    put16(i); /* the intent channel: 0 if none ever came (protocol version 2) */
    put16(out_steer);
    put16(out_thr);
    put16(last_cmd_seq);
    put16(n_ok);
    put16(n_bad_crc);
    put16(n_bad_frame);
    put16(n_stale);
    put16(n_rejected);
    put32(now_us() / 1000UL);
    pkt_send();
}

static uint8_t rc_ok(uint32_t ms)
{
    uint8_t ok;
    ATOMIC_BLOCK(ATOMIC_RESTORESTATE)
    {
        ok = (rc_seen & 3) == 3 && (uint32_t)(ms - rc_ms[CH_STEER]) < RC_TIMEOUT_US / 1000 &&
             (uint32_t)(ms - rc_ms[CH_THR]) < RC_TIMEOUT_US / 1000;
    }
    return ok;
}

static uint16_t rc_get(uint8_t ch)
{
    uint16_t v;
    ATOMIC_BLOCK(ATOMIC_RESTORESTATE) { v = rc_us[ch]; }
    return v;
}

static uint8_t throttle_off_neutral(void)
{
    uint16_t t = rc_get(CH_THR);
    return (t > neutral_us ? t - neutral_us : neutral_us - t) > OVERRIDE_US;
}

static void send_mode_ack(uint8_t requested, uint8_t reason, uint16_t seq)
{
    pkt_begin(PKT_MODE_ACK);
    put8(mode);
    put8(requested);
    put8(reason == REASON_OK);
    put8(reason);
    put16(seq);
    pkt_send();
}

static void handle_packet(const uint8_t *p, uint8_t n, uint32_t now)
{
    if (n < 5) {
        n_bad_frame++;
        return;
    }
    if (crc16(p, (uint8_t)(n - 2)) != get16(p + n - 2)) {
        n_bad_crc++;
        return;
    }
    uint8_t type = p[0];
    uint16_t seq = get16(p + 1);
    uint8_t len = (uint8_t)(n - 5); /* payload */
    const uint8_t *q = p + 3;
    uint8_t want = type == PKT_HELLO ? 5 : type == PKT_COMMAND ? 6 : type == PKT_MODE_REQUEST ? 1 :
                   type == PKT_HEARTBEAT ? 0 : 0xFF;
    if (len != want) {
        n_bad_frame++;
        return;
    }
    if (type == PKT_HELLO) { /* starts a session at any seq: the board goes (or stays) manual */
        last_seq = seq;
        last_host_us = now;
        n_ok++;
        if (q[0] == PROTOCOL_VERSION) {
            uint16_t nu = get16(q + 1), cu = get16(q + 3);
            session = 1;
            mode = MODE_MANUAL;
            cmd_valid = 0;
            if (nu >= 1000 && nu <= 2000)
                neutral_us = nu;
            if (cu >= 1000 && cu <= 2000)
                center_us = cu;
        } else {
            session = 0;
            mode = MODE_MANUAL;
        }
        send_hello(PKT_HELLO_ACK);
        return;
    }
    if (!session) {
        n_rejected++;
        if (type == PKT_MODE_REQUEST)
            send_mode_ack(q[0], REASON_NO_SESSION, seq);
        return;
    }
    if ((int16_t)(seq - last_seq) <= 0) { /* replayed or out of order */
        n_stale++;
        return;
    }
    if (type == PKT_COMMAND) {
        uint16_t s = get16(q + 2), t = get16(q + 4);
        if (s < PULSE_MIN_US || s > PULSE_MAX_US || t < PULSE_MIN_US || t > PULSE_MAX_US || q[0] > MODE_AUTONOMOUS) {
            n_bad_frame++;
            return;
        }
        last_seq = seq;
        last_host_us = now;
        if (q[0] != mode) { /* a command for another mode than the board's: never acted on */
            n_rejected++;
            return;
        }
        n_ok++;
        if (mode == MODE_AUTONOMOUS) {
            cmd_steer = s;
            cmd_thr = t;
            cmd_valid = 1;
            last_cmd_us = now;
            last_cmd_seq = seq;
        }
        return;
    }
    last_seq = seq;
    last_host_us = now;
    n_ok++;
    if (type == PKT_MODE_REQUEST) {
        uint8_t req = q[0], reason = REASON_OK;
        if (req > MODE_AUTONOMOUS)
            reason = REASON_BAD_MODE;
        else if (req == MODE_AUTONOMOUS && mode != MODE_AUTONOMOUS) {
            if (!rc_ok(ms_count))
                reason = REASON_RC_LOST;
            else if (throttle_off_neutral())
                reason = REASON_RC_THROTTLE;
        }
        if (reason == REASON_OK) {
            if (req == MODE_AUTONOMOUS && mode != MODE_AUTONOMOUS) {
                cmd_valid = 0; /* neutral until the first command of this mode */
                cmd_steer = center_us;
                cmd_thr = neutral_us;
                last_cmd_us = now;
            }
            mode = req;
        }
        send_mode_ack(req, reason, seq);
    }
    /* HEARTBEAT: the host is alive, nothing else */
}

/* COBS-decode in place; returns the decoded length, or 0xFF when the frame is malformed */
static uint8_t cobs_decode(uint8_t *buf, uint8_t n)
{
    uint8_t r = 0, w = 0;
    while (r < n) {
        uint8_t code = buf[r++];
        if (code == 0 || (uint8_t)(r + code - 1) > n)
            return 0xFF;
        for (uint8_t i = 1; i < code; i++)
            buf[w++] = buf[r++];
        if (code < 0xFF && r < n)
            buf[w++] = 0;
    }
    return w;
}

static uint8_t frame[MAX_PACKET + 8];
static uint8_t frame_n, frame_over;

static void poll_serial(void)
{
    while (rx_tail != rx_head) {
        uint8_t b = rx_ring[rx_tail];
        rx_tail++;
        if (b != 0) {
            if (frame_n < sizeof(frame))
                frame[frame_n++] = b;
            else
                frame_over = 1;
            continue;
        }
        if (frame_over) {
            n_bad_frame++;
        } else if (frame_n) {
            uint8_t n = cobs_decode(frame, frame_n);
            if (n == 0xFF)
                n_bad_frame++;
            else
                handle_packet(frame, n, now_us());
        }
        frame_n = 0;
        frame_over = 0;
    }
}

static void set_outputs(uint16_t s, uint16_t t)
{
    out_steer = s;
    out_thr = t;
    uint16_t a = (uint16_t)(s * 2 - 1), b = (uint16_t)(t * 2 - 1); /* high for OCR + 1 ticks of 0.5 us */
    ATOMIC_BLOCK(ATOMIC_RESTORESTATE)
    {
        OCR1A = a;
        OCR1B = b;
    }
}

static void update_outputs(uint32_t now)
{
    uint8_t f = flags & FLAG_WATCHDOG_RESET;
    uint8_t rc = rc_ok(ms_count);
    if (!rc)
        f |= FLAG_RC_LOST;
    if (!session)
        f |= FLAG_NO_SESSION;
    if (session && (uint32_t)(now - last_host_us) >= HOST_SILENT_US)
        f |= FLAG_HOST_SILENT;
    uint16_t s, t;
    if (mode != MODE_AUTONOMOUS) { /* manual, recording: the receiver drives */
        s = rc ? rc_get(CH_STEER) : center_us;
        t = rc ? rc_get(CH_THR) : neutral_us;
    } else if (rc && throttle_off_neutral()) { /* the transmitter overrides the host at once */
        f |= FLAG_RC_OVERRIDE;
        s = rc_get(CH_STEER);
        t = rc_get(CH_THR);
    } else if (!cmd_valid || (uint32_t)(now - last_cmd_us) >= COMMAND_TIMEOUT_US) {
        f |= FLAG_FAILSAFE; /* neutral throttle, steering held (centred before the first command) */
        s = cmd_valid ? cmd_steer : center_us;
        t = neutral_us;
    } else {
        s = cmd_steer;
        t = cmd_thr;
    }
    if ((f ^ flags) & FLAG_FAILSAFE) {
        if (f & FLAG_FAILSAFE)
            PORTB |= (1 << PB7);
        else
            PORTB &= (uint8_t)~(1 << PB7);
    }
    flags = f;
    if (s != out_steer || t != out_thr)
        set_outputs(s, t);
}

static void init(void)
{
    uint8_t mcusr = MCUSR;
    MCUSR = 0;
    wdt_disable();
    reset_cause = mcusr;
    if (mcusr & (1 << WDRF))
        flags |= FLAG_WATCHDOG_RESET;

    /* outputs: Timer1 fast PWM, TOP = ICR1 (mode 14), prescaler 8: 0.5 us ticks, 20 ms frame */
    DDRB |= (1 << PB5) | (1 << PB6) | (1 << PB7);
    ICR1 = 39999;
    set_outputs(center_us, neutral_us);
    TCCR1A = (1 << COM1A1) | (1 << COM1B1) | (1 << WGM11);
    TCCR1B = (1 << WGM13) | (1 << WGM12) | (1 << CS11);

    /* receiver: Timer4 / Timer5 free running at 0.5 us with input capture, rising edge first */
    DDRL &= (uint8_t)~((1 << PL0) | (1 << PL1));
    TCCR4A = 0;
    TCCR4B = (1 << ICNC4) | (1 << ICES4) | (1 << CS41);
    TIMSK4 = (1 << ICIE4);
    TCCR5A = 0;
    TCCR5B = (1 << ICNC5) | (1 << ICES5) | (1 << CS51);
    TIMSK5 = (1 << ICIE5);
    DDRE &= (uint8_t)~((1 << PE4) | (1 << PE5));
    EICRB = (EICRB & (uint8_t)~((1 << ISC41) | (1 << ISC40) | (1 << ISC51) | (1 << ISC50))) | (1 << ISC40) |
            (1 << ISC50); /* INT4 (aux) and INT5 (intent) on any change */
    EIMSK |= (1 << INT4) | (1 << INT5);

    /* time: Timer0 CTC at 1 kHz */
    TCCR0A = (1 << WGM01);
    TCCR0B = (1 << CS01) | (1 << CS00);
    OCR0A = 249;
    TIMSK0 = (1 << OCIE0A);

    /* serial: 115200 8N1 (U2X, UBRR 16, as the Arduino core) */
    UCSR0A = (1 << U2X0);
    UBRR0 = 16;
    UCSR0C = (1 << UCSZ01) | (1 << UCSZ00);
    UCSR0B = (1 << RXEN0) | (1 << TXEN0) | (1 << RXCIE0);

    wdt_enable(WDTO_500MS);
    set_sleep_mode(SLEEP_MODE_IDLE);
    sei();
}

int main(void)
{
    init();
    send_hello(PKT_BOOT);
    uint32_t next_status = now_us() + STATUS_PERIOD_US;
    for (;;) {
        wdt_reset();
        poll_serial();
        uint32_t now = now_us();
        update_outputs(now);
        if ((int32_t)(now - next_status) >= 0) {
            next_status += STATUS_PERIOD_US;
            if ((int32_t)(now - next_status) >= 0)
                next_status = now + STATUS_PERIOD_US;
            send_status();
        }
        cli();
        if (rx_tail == rx_head) { /* nothing to do until the next interrupt (at most 1 ms) */
            sleep_enable();
            sei();
            sleep_cpu();
            sleep_disable();
        }
        sei();
    }
}
