/* hmt_sim: runs the real firmware ELF in simavr (ATmega2560, 16 MHz) as the car's board.
 *
 *   hmt_sim <firmware.elf> [--speed X]
 *
 * - its USART0 is bridged to a pseudo-terminal (the host code opens the slave with pyserial); bytes from
 *   the host reach the AVR at the line rate of 115200 baud (one byte per 10 bit times of simulated time);
 * - it feeds receiver pulses into D49 (PL0, steering), D48 (PL1, throttle), D2 (PE4, aux) and D3 (PE5,
 *   intent), one frame every 20 ms, channels 3 ms apart, widths set on stdin;
 * - it measures the servo (D11, PB5) and ESC (D12, PB6) pulses and the fail-safe LED (D13, PB7) in
 *   simulated time;
 * - simulated time is paced to the wall clock (x `--speed`), so the host's timing is the real one.
 *
 * stdout, one event a line, times in simulated microseconds since the start:
 *   PTY <path>                       once, first: the slave device to open
 *   PULSE steer|thr <start> <width>  an output pulse (width in us, 1/16 us resolution)
 *   LED <t> 0|1                      the fail-safe LED
 *   RXEND <t>                        a frame delimiter (0x00) from the host reached the AVR's receiver
 *   RESET <t>                        the AVR was reset (stdin RESET)
 *   MARK <id> <t>                    answer to stdin MARK <id>
 * stdin commands: RC <steer_us> <thr_us> <aux_us> [<intent_us>] (0: no pulses on that channel; without
 * <intent_us> the intent channel keeps its width, no pulses at the start), RESET, MARK <id>, QUIT.
 */
#define _GNU_SOURCE
#include <errno.h>
#include <fcntl.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <termios.h>
#include <time.h>
#include <unistd.h>

#include "avr_extint.h"
#include "avr_ioport.h"
#include "avr_timer.h"
#include "avr_uart.h"
#include "sim_avr.h"
#include "sim_elf.h"

#define FREQ 16000000UL
#define CYCLES_PER_US 16
#define CYCLES_PER_BYTE (FREQ / 11520) /* 10 bits at 115200 baud */

static avr_t *avr;
static int pty_master = -1;
static double speed = 1.0;

static double t_us(avr_cycle_count_t c) { return (double)c / CYCLES_PER_US; }

/* ---- receiver pulses -------------------------------------------------------------------------- */
typedef struct {
    avr_irq_t *irq;
    volatile int width_us; /* 0: no pulses */
    int high;
    int cur;
} rc_channel_t;
#define RC_CHANNELS 4 /* steering, throttle, aux, intent */
static rc_channel_t rc[RC_CHANNELS];

static avr_cycle_count_t rc_tick(avr_t *a, avr_cycle_count_t when, void *param)
{
    (void)a;
    rc_channel_t *ch = param;
    if (ch->high) {
        avr_raise_irq(ch->irq, 0);
        ch->high = 0;
        return when + (avr_cycle_count_t)(20000 - ch->cur) * CYCLES_PER_US;
    }
    ch->cur = ch->width_us;
    if (ch->cur <= 0)
        return when + 20000 * CYCLES_PER_US;
    avr_raise_irq(ch->irq, 1);
    ch->high = 1;
    return when + (avr_cycle_count_t)ch->cur * CYCLES_PER_US;
}

/* ---- output pulses and the LED ---------------------------------------------------------------- */
typedef struct {
    const char *name;
    avr_cycle_count_t rise;
    int level;
} out_pin_t;
static out_pin_t outs[2] = {{"steer", 0, 0}, {"thr", 0, 0}};

static void out_notify(avr_irq_t *irq, uint32_t value, void *param)
{
    (void)irq;
    out_pin_t *o = param;
    int v = value ? 1 : 0;
    if (v == o->level)
        return;
    o->level = v;
    if (v)
        o->rise = avr->cycle;
    else if (o->rise)
        printf("PULSE %s %.4f %.4f\n", o->name, t_us(o->rise), (double)(avr->cycle - o->rise) / CYCLES_PER_US);
}

static int led_level = -1;
static void led_notify(avr_irq_t *irq, uint32_t value, void *param)
{
    (void)irq;
    (void)param;
    int v = value ? 1 : 0;
    if (v != led_level) {
        led_level = v;
        printf("LED %.4f %d\n", t_us(avr->cycle), v);
    }
}

/* ---- the UART bridge -------------------------------------------------------------------------- */
static uint8_t to_avr[1 << 16];
static size_t to_head, to_tail; /* ring indices, mod sizeof */
static int xon = 1;

static void uart_out(avr_irq_t *irq, uint32_t value, void *param)
{
    (void)irq;
    (void)param;
    uint8_t b = (uint8_t)value;
    if (write(pty_master, &b, 1) < 0) { /* nobody reading and the buffer full: the byte is lost, like a wire */
    }
}
static void uart_xon(avr_irq_t *irq, uint32_t value, void *param) { (void)irq; (void)value; (void)param; xon = 1; }
static void uart_xoff(avr_irq_t *irq, uint32_t value, void *param) { (void)irq; (void)value; (void)param; xon = 0; }

static avr_irq_t *uart_in;
static avr_cycle_count_t feed_tick(avr_t *a, avr_cycle_count_t when, void *param)
{
    (void)a;
    (void)param;
    if (xon && to_tail != to_head) {
        uint8_t b = to_avr[to_tail];
        to_tail = (to_tail + 1) % sizeof(to_avr);
        avr_raise_irq(uart_in, b);
        if (b == 0)
            printf("RXEND %.4f\n", t_us(when + CYCLES_PER_BYTE)); /* the AVR has the byte one byte time later */
    }
    return when + CYCLES_PER_BYTE;
}

static void read_pty(void)
{
    uint8_t buf[4096];
    for (;;) {
        ssize_t n = read(pty_master, buf, sizeof(buf));
        if (n <= 0)
            return;
        for (ssize_t i = 0; i < n; i++) {
            size_t next = (to_head + 1) % sizeof(to_avr);
            if (next == to_tail)
                break;
            to_avr[to_head] = buf[i];
            to_head = next;
        }
    }
}

static void start_timers(void)
{
    avr_cycle_timer_register(avr, CYCLES_PER_BYTE, feed_tick, NULL);
    for (int i = 0; i < RC_CHANNELS; i++) {
        rc[i].high = 0;
        avr_cycle_timer_register(avr, (avr_cycle_count_t)(1000 + 3000 * i) * CYCLES_PER_US, rc_tick, &rc[i]);
    }
}

/* ---- stdin commands --------------------------------------------------------------------------- */
static char line[256];
static size_t line_n;
static int quit;

static void command(char *s)
{
    int a, b, c, d;
    char id[64];
    int n = sscanf(s, "RC %d %d %d %d", &a, &b, &c, &d);
    if (n >= 3) {
        rc[0].width_us = a;
        rc[1].width_us = b;
        rc[2].width_us = c;
        if (n == 4) /* the intent channel: optional, so that 3-value commands keep working */
            rc[3].width_us = d;
    } else if (!strncmp(s, "RESET", 5)) {
        printf("RESET %.4f\n", t_us(avr->cycle));
        avr_reset(avr); /* this also cancels the cycle timers: start ours again */
        for (int i = 0; i < RC_CHANNELS; i++)
            if (rc[i].high)
                avr_raise_irq(rc[i].irq, 0); /* a pulse cut by the reset */
        outs[0].rise = outs[1].rise = 0;
        start_timers();
    } else if (sscanf(s, "MARK %63s", id) == 1) {
        printf("MARK %s %.4f\n", id, t_us(avr->cycle));
    } else if (!strncmp(s, "QUIT", 4)) {
        quit = 1;
    }
}

static void read_stdin(void)
{
    char buf[512];
    ssize_t n = read(0, buf, sizeof(buf));
    if (n == 0) {
        quit = 1;
        return;
    }
    for (ssize_t i = 0; i < n; i++) {
        if (buf[i] == '\n') {
            line[line_n] = 0;
            command(line);
            line_n = 0;
        } else if (line_n < sizeof(line) - 1) {
            line[line_n++] = buf[i];
        }
    }
}

static double wall_us(void)
{
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return ts.tv_sec * 1e6 + ts.tv_nsec / 1e3;
}

static void no_sleep(avr_t *a, avr_cycle_count_t how_long) { (void)a; (void)how_long; }

int main(int argc, char **argv)
{
    if (argc < 2) {
        fprintf(stderr, "usage: %s firmware.elf [--speed X]\n", argv[0]);
        return 2;
    }
    for (int i = 2; i + 1 < argc; i++)
        if (!strcmp(argv[i], "--speed"))
            speed = atof(argv[++i]);
    setvbuf(stdout, NULL, _IOLBF, 0);

    elf_firmware_t fw;
    memset(&fw, 0, sizeof(fw));
    if (elf_read_firmware(argv[1], &fw)) {
        fprintf(stderr, "hmt_sim: cannot read %s\n", argv[1]);
        return 2;
    }
    strcpy(fw.mmcu, "atmega2560");
    fw.frequency = FREQ;
    avr = avr_make_mcu_by_name(fw.mmcu);
    if (!avr) {
        fprintf(stderr, "hmt_sim: simavr has no atmega2560 core\n");
        return 2;
    }
    avr_init(avr);
    avr_load_firmware(avr, &fw);
    avr->sleep = no_sleep; /* the pacing below keeps simulated time to the wall clock */
    avr->log = 0;

    /* the pty: raw, the slave kept open here so that its settings stay and a host may come and go */
    pty_master = posix_openpt(O_RDWR | O_NOCTTY);
    if (pty_master < 0 || grantpt(pty_master) || unlockpt(pty_master)) {
        perror("hmt_sim: pty");
        return 2;
    }
    char *slave_name = ptsname(pty_master);
    int slave = open(slave_name, O_RDWR | O_NOCTTY);
    struct termios tio;
    tcgetattr(slave, &tio);
    cfmakeraw(&tio);
    tcsetattr(slave, TCSANOW, &tio);
    fcntl(pty_master, F_SETFL, O_NONBLOCK);
    fcntl(0, F_SETFL, O_NONBLOCK);
    printf("PTY %s\n", slave_name);

    uint32_t f = 0; /* no stdio echo of the UART, no sleeping while the firmware polls it */
    avr_ioctl(avr, AVR_IOCTL_UART_SET_FLAGS('0'), &f);
    /* simavr keeps polling a "low level" INT4 every cycle once the pin fell while EICRB was still 0 (as at
     * reset), even after the firmware chose "any change": the real chip does not; switch that off */
    avr_extint_set_strict_lvl_trig(avr, 4, 0);
    avr_extint_set_strict_lvl_trig(avr, 5, 0); /* the same for INT5 (the intent channel) */
    uart_in = avr_io_getirq(avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_INPUT);
    avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_OUTPUT), uart_out, NULL);
    avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_OUT_XON), uart_xon, NULL);
    avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_OUT_XOFF), uart_xoff, NULL);
    rc[0].irq = avr_io_getirq(avr, AVR_IOCTL_IOPORT_GETIRQ('L'), 0);
    rc[1].irq = avr_io_getirq(avr, AVR_IOCTL_IOPORT_GETIRQ('L'), 1);
    rc[2].irq = avr_io_getirq(avr, AVR_IOCTL_IOPORT_GETIRQ('E'), 4);
    rc[3].irq = avr_io_getirq(avr, AVR_IOCTL_IOPORT_GETIRQ('E'), 5);
    start_timers();
    /* the pulses as Timer1's output compare units drive D11 / D12 (with COM1x1 set the timer, not PORTB,
     * owns the pin; simavr would also pass PORTB writes to the pin's IRQ) */
    avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_TIMER_GETIRQ('1'), TIMER_IRQ_OUT_COMP + 0), out_notify, &outs[0]);
    avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_TIMER_GETIRQ('1'), TIMER_IRQ_OUT_COMP + 1), out_notify, &outs[1]);
    avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_IOPORT_GETIRQ('B'), 7), led_notify, NULL);

    double wall0 = wall_us();
    const avr_cycle_count_t chunk = 1000 * CYCLES_PER_US; /* 1 ms of simulated time between I/O polls */
    while (!quit) {
        avr_cycle_count_t target = avr->cycle + chunk;
        while (avr->cycle < target) {
            int state = avr_run(avr);
            if (state == cpu_Done || state == cpu_Crashed) {
                fprintf(stderr, "hmt_sim: the AVR stopped (state %d) at %.0f us\n", state, t_us(avr->cycle));
                return 3;
            }
        }
        read_pty();
        read_stdin();
        if (speed > 0) {
            double sim = t_us(avr->cycle) / speed, wall = wall_us() - wall0;
            if (sim > wall)
                usleep((useconds_t)(sim - wall));
            else if (wall - sim > 20000) /* behind (a loaded host): do not sprint to catch up */
                wall0 += wall - sim - 20000;
        }
    }
    close(slave);
    return 0;
}
