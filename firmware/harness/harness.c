/*
 * triscan-simavr: runs the real firmware (.elf) in simavr, bridges UART0 to a
 * pseudo-terminal and reports the board's output pins, so the host driver can
 * talk to the firmware exactly as to a board on /dev/ttyACM0 and tests can
 * check what the pins really did.
 *
 * Usage:
 *   triscan-simavr [--step PD2] [--dir PD5] [--enable PB0]
 *                  [--laser PB4 --laser PB5 ...] [--tick-us 2000] firmware.elf
 *
 * Standard output, one event per line (times in microseconds of simulated time):
 *   pty /dev/pts/N          first line: the serial port to open
 *   <us> STEPS <net> <n>    since the last TICK: n rising edges on STEP, net of them
 *                           with DIR high minus those with DIR low (counted here, as
 *                           a line per pulse would outrun the host's reader)
 *   <us> DIR <0|1>          DIR changed
 *   <us> ENABLE <0|1>       driver enabled (1) or disabled (0); the pin is active low
 *   <us> LASER <i> <0|1>    laser output i changed
 *   <us> TICK <mono_us>     simulated time passed (flushes the lines before it);
 *                           mono_us: CLOCK_MONOTONIC when written, so that the host
 *                           knows which TICK comes after a reply it has read
 * The defaults are the CNC shield pin map of firmware/BOARD.md.
 */
#define _GNU_SOURCE
#include <errno.h>
#include <pthread.h>
#include <signal.h>
#include <stdarg.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/prctl.h>
#include <time.h>
#include <unistd.h>

#include "avr_ioport.h"
#include "avr_uart.h"
#include "sim_avr.h"
#include "sim_cycle_timers.h"
#include "sim_time.h"
#include "sim_elf.h"
#include "uart_pty.h"

#define MAX_LASERS 4

typedef struct {
    char port;
    int bit;
} pin_t;

static avr_t *avr;
static uart_pty_t uart_pty;
static volatile sig_atomic_t stop_requested;
static int dir_level;
static int step_level;
static int laser_level[MAX_LASERS];
static int enable_level = -1;
static uint32_t tick_us = 2000;
static long steps_net, steps_pulses;

static double now_us(void)
{
    return (double)avr->cycle * 1e6 / (double)avr->frequency;
}

static double mono_us(void)
{
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return (double)ts.tv_sec * 1e6 + (double)ts.tv_nsec / 1e3;
}

static void emit(const char *fmt, ...) __attribute__((format(printf, 1, 2)));
static void emit(const char *fmt, ...)
{
    va_list ap;
    printf("%.1f ", now_us());
    va_start(ap, fmt);
    vprintf(fmt, ap);
    va_end(ap);
    putchar('\n');
    if (ferror(stdout)) /* the host went away */
        stop_requested = 1;
}

static void on_step(struct avr_irq_t *irq, uint32_t value, void *param)
{
    (void)irq;
    (void)param;
    int level = value ? 1 : 0;
    if (level && !step_level) {
        steps_net += dir_level ? 1 : -1;
        steps_pulses++;
    }
    step_level = level;
}

static void on_dir(struct avr_irq_t *irq, uint32_t value, void *param)
{
    (void)irq;
    (void)param;
    int level = value ? 1 : 0;
    if (level != dir_level && steps_pulses) { /* keep the steps before a reversal apart */
        emit("STEPS %ld %ld", steps_net, steps_pulses);
        steps_net = steps_pulses = 0;
    }
    if (level != dir_level)
        emit("DIR %d", level);
    dir_level = level;
}

static void on_enable(struct avr_irq_t *irq, uint32_t value, void *param)
{
    (void)irq;
    (void)param;
    int enabled = value ? 0 : 1; /* A4988 ENABLE is active low */
    if (enabled != enable_level)
        emit("ENABLE %d", enabled);
    enable_level = enabled;
}

static void on_laser(struct avr_irq_t *irq, uint32_t value, void *param)
{
    (void)irq;
    int i = (int)(intptr_t)param;
    int level = value ? 1 : 0;
    if (level != laser_level[i])
        emit("LASER %d %d", i, level);
    laser_level[i] = level;
}

static avr_cycle_count_t on_tick(struct avr_t *a, avr_cycle_count_t when, void *param)
{
    (void)param;
    if (steps_pulses) {
        emit("STEPS %ld %ld", steps_net, steps_pulses);
        steps_net = steps_pulses = 0;
    }
    emit("TICK %.0f", mono_us());
    fflush(stdout);
    return when + avr_usec_to_cycles(a, tick_us);
}

static int parse_pin(const char *text, pin_t *pin)
{
    if (strlen(text) != 3 || text[0] != 'P' || text[1] < 'B' || text[1] > 'D' ||
        text[2] < '0' || text[2] > '7')
        return -1;
    pin->port = text[1];
    pin->bit = text[2] - '0';
    return 0;
}

static void watch(pin_t pin, avr_irq_notify_t fn, void *param)
{
    avr_irq_t *irq = avr_io_getirq(avr, AVR_IOCTL_IOPORT_GETIRQ(pin.port), pin.bit);
    avr_irq_register_notify(irq, fn, param);
}

static void on_signal(int sig)
{
    (void)sig;
    stop_requested = 1;
}

static void usage(void)
{
    fprintf(stderr,
            "usage: triscan-simavr [--step PD2] [--dir PD5] [--enable PB0] "
            "[--laser PIN]... [--tick-us N] firmware.elf\n");
    exit(2);
}

int main(int argc, char **argv)
{
    pin_t step = {'D', 2}, dir = {'D', 5}, enable = {'B', 0};
    pin_t lasers[MAX_LASERS] = {{'B', 4}, {'B', 5}, {'C', 3}, {'C', 2}};
    int n_lasers = 0, custom_lasers = 0;
    const char *elf = NULL;

    for (int i = 1; i < argc; i++) {
        const char *a = argv[i];
        const char *v = i + 1 < argc ? argv[i + 1] : NULL;
        pin_t *target = NULL;
        if (!strcmp(a, "--step"))
            target = &step;
        else if (!strcmp(a, "--dir"))
            target = &dir;
        else if (!strcmp(a, "--enable"))
            target = &enable;
        else if (!strcmp(a, "--laser")) {
            if (!custom_lasers) {
                custom_lasers = 1;
                n_lasers = 0;
            }
            if (n_lasers == MAX_LASERS)
                usage();
            target = &lasers[n_lasers++];
        } else if (!strcmp(a, "--tick-us")) {
            if (!v || atoi(v) <= 0)
                usage();
            tick_us = (uint32_t)atoi(v);
            i++;
            continue;
        } else if (a[0] == '-')
            usage();
        else {
            elf = a;
            continue;
        }
        if (!v || parse_pin(v, target))
            usage();
        i++;
    }
    if (!custom_lasers)
        n_lasers = MAX_LASERS;
    if (!elf)
        usage();

    /* Die with the host process, so no orphan simulator keeps a pty open. */
    prctl(PR_SET_PDEATHSIG, SIGTERM);
    signal(SIGTERM, on_signal);
    signal(SIGINT, on_signal);
    signal(SIGPIPE, SIG_IGN);

    elf_firmware_t fw;
    memset(&fw, 0, sizeof(fw));
    if (elf_read_firmware(elf, &fw) != 0) {
        fprintf(stderr, "triscan-simavr: cannot read firmware %s\n", elf);
        return 1;
    }
    if (!fw.mmcu[0])
        strcpy(fw.mmcu, "atmega328p");
    if (!fw.frequency)
        fw.frequency = 16000000;
    avr = avr_make_mcu_by_name(fw.mmcu);
    if (!avr) {
        fprintf(stderr, "triscan-simavr: unknown MCU %s\n", fw.mmcu);
        return 1;
    }
    avr_init(avr);
    avr_load_firmware(avr, &fw);
    avr->log = 0;

    uart_pty_init(avr, &uart_pty);
    uart_pty_connect(&uart_pty, '0');
    /* The default flag makes simavr sleep 60-150 ms before each transmitted byte. */
    uint32_t flags = 0;
    avr_ioctl(avr, AVR_IOCTL_UART_GET_FLAGS('0'), &flags);
    flags &= ~AVR_UART_FLAG_POLL_SLEEP;
    avr_ioctl(avr, AVR_IOCTL_UART_SET_FLAGS('0'), &flags);

    watch(step, on_step, NULL);
    watch(dir, on_dir, NULL);
    watch(enable, on_enable, NULL);
    for (int i = 0; i < n_lasers; i++)
        watch(lasers[i], on_laser, (void *)(intptr_t)i);
    avr_cycle_timer_register_usec(avr, tick_us, on_tick, NULL);

    printf("pty %s\n", uart_pty.pty.slavename);
    fflush(stdout);

    int state = cpu_Running;
    while (!stop_requested && state != cpu_Done && state != cpu_Crashed)
        state = avr_run(avr);
    fflush(stdout);
    if (state == cpu_Crashed)
        fprintf(stderr, "triscan-simavr: firmware crashed at pc 0x%04x\n", avr->pc);
    /* uart_pty_stop() can hang in pthread_join: cancel its thread instead. */
    pthread_cancel(uart_pty.thread);
    return state == cpu_Crashed ? 1 : 0;
}
