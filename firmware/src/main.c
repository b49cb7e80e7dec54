/* main.c - triscan turntable firmware: serial protocol 1 (firmware/PROTOCOL.md)
 *
 * ATmega328P at 16 MHz (Arduino Uno), A4988 stepper driver, up to four
 * laser MOSFETs.  Timer0: 1 ms tick (laser watchdog).  Timer1: step
 * generation (motion.c).  UART0: 115200 baud, interrupt driven (uart.c).
 * The main loop sleeps (idle mode) whenever it has nothing to do.
 */
#include <avr/interrupt.h>
#include <avr/io.h>
#include <avr/pgmspace.h>
#include <avr/sleep.h>
#include <avr/wdt.h>
#include <stdint.h>
#include <string.h>

#include "board.h"
#include "motion.h"
#include "sdouble.h"
#include "settings.h"
#include "uart.h"

#if defined(__has_include)
#if __has_include(<avr/avr_mcu_section.h>)
/* tells simavr the MCU and clock; the section is not part of the .hex */
#include <avr/avr_mcu_section.h>
AVR_MCU(F_CPU, "atmega328p");
#endif
#endif

#ifndef FW_NAME
#define FW_NAME    "triscan" /* PROTOCOL.md section 4, ID */
#endif
#define FW_VERSION "0.1.0"
#define PROTOCOL   "1"

#define MAX_LINE   64
#define ECHO_MAX   16
#define REPLY_CAP  128 /* protocol replies are <= 80 bytes; headroom for extreme settings */
#define MAX_LASERS 4
#define MAX_TARGET_STEPS 16777216UL /* 2^24 */
#define MAX_TOKENS 4 /* stored tokens: [N], keyword, 2 arguments */

/* ------------------------------------------------------------------ hardware */

static volatile uint8_t laser_mask;   /* bit i: laser i on */
static volatile uint32_t idle_ms;     /* ms since the last line that fed the watchdog */
static volatile uint32_t wd_limit;    /* watchdog_ms, 0: off */
static volatile uint8_t wd_suspended; /* a WAIT is pending */
static volatile uint8_t wd_fired;     /* the watchdog switched lasers off: tell the host */
static uint8_t motor_on;

static void laser_apply(uint8_t m)
{
    if (m & 1) LASER0_PORT |= (1 << LASER0_BIT); else LASER0_PORT &= (uint8_t)~(1 << LASER0_BIT);
    if (m & 2) LASER1_PORT |= (1 << LASER1_BIT); else LASER1_PORT &= (uint8_t)~(1 << LASER1_BIT);
    if (m & 4) LASER2_PORT |= (1 << LASER2_BIT); else LASER2_PORT &= (uint8_t)~(1 << LASER2_BIT);
    if (m & 8) LASER3_PORT |= (1 << LASER3_BIT); else LASER3_PORT &= (uint8_t)~(1 << LASER3_BIT);
}

static void lasers_set_mask(uint8_t m)
{
    cli();
    laser_mask = m;
    laser_apply(m);
    sei();
}

static void lasers_off(void) { lasers_set_mask(0); }

static void idle_reset(void)
{
    cli();
    idle_ms = 0;
    sei();
}

static void motor_enable(uint8_t on)
{
    motor_on = on;
    if (on)
        MOTOR_ON();
    else
        MOTOR_OFF();
}

static void hw_init(void)
{
    laser_apply(0);
    LASER0_DDR |= (1 << LASER0_BIT);
    LASER1_DDR |= (1 << LASER1_BIT);
    LASER2_DDR |= (1 << LASER2_BIT);
    LASER3_DDR |= (1 << LASER3_BIT);
    EN_DDR |= (1 << EN_BIT);
    motor_enable(1);
    /* Timer0: CTC, clk/64, 250 counts = 1 ms */
    TCCR0A = (1 << WGM01);
    OCR0A = 249;
    TIMSK0 = (1 << OCIE0A);
    TCCR0B = (1 << CS01) | (1 << CS00);
}

ISR(TIMER0_COMPA_vect)
{
    uint32_t t = idle_ms;
    if (t != UINT32_MAX)
        idle_ms = ++t;
    if (!wd_suspended && wd_limit && t >= wd_limit && laser_mask) {
        laser_mask = 0;
        laser_apply(0);
        wd_fired = 1;
    }
}

/* ------------------------------------------------------------------ replies */

static char reply[REPLY_CAP];
static uint8_t rlen;
static char last_reply[REPLY_CAP];
static uint8_t last_len, have_last;

static void r_reset(void) { rlen = 0; }

static void r_char(char c)
{
    if (rlen < REPLY_CAP)
        reply[rlen++] = c;
}

static void r_P(const char *s)
{
    char c;
    while ((c = (char)pgm_read_byte(s++)) != 0)
        r_char(c);
}

static void r_mem(const char *s, uint8_t n)
{
    while (n--)
        r_char(*s++);
}

/* a received token, printable ASCII only, at most ECHO_MAX characters */
static void r_echo(const uint8_t *s, uint8_t n)
{
    uint8_t i;
    for (i = 0; i < n && i < ECHO_MAX; i++)
        r_char((s[i] > ' ' && s[i] <= '~') ? (char)s[i] : '?');
}

static void r_u32(uint32_t v)
{
    char d[10];
    uint8_t n = 0;
    do {
        d[n++] = (char)('0' + v % 10);
        v /= 10;
    } while (v);
    while (n)
        r_char(d[--n]);
}

/* a position: steps / steps_per_deg with 4 decimals, never "-0.0000" */
static void r_pos(int32_t steps)
{
    char buf[72];
    uint8_t n = sd_format(sd_div(sd_from_i32(steps), settings.steps_per_deg), 4, buf, sizeof buf);
    uint8_t i, zero = 1;
    for (i = 0; i < n; i++)
        if (buf[i] >= '1' && buf[i] <= '9')
            zero = 0;
    if (zero && buf[0] == '-')
        r_mem(buf + 1, n - 1);
    else
        r_mem(buf, n);
}

/* a setting with up to 6 decimals, trailing zeros and point removed */
static void r_decimal(sd_t v)
{
    char buf[72];
    uint8_t n = sd_format(v, 6, buf, sizeof buf);
    while (n && buf[n - 1] == '0')
        n--;
    if (n && buf[n - 1] == '.')
        n--;
    r_mem(buf, n);
}

static void send_line(const char *s, uint8_t n)
{
    uart_write(s, n);
    uart_putc('\n');
}

static void send_reply(void) { send_line(reply, rlen); }

static void remember_reply(void)
{
    memcpy(last_reply, reply, rlen);
    last_len = rlen;
    have_last = 1;
}

/* ------------------------------------------------------------------ lines */

static uint8_t line[MAX_LINE];
static uint8_t line_len, line_over; /* assembler */
static uint8_t ev_ready, ev_len, ev_long; /* a complete line waits in line[] */

/* feed one received byte; 1 when a line is complete */
static uint8_t assemble(uint8_t c)
{
    if (c == '\r')
        return 0;
    if (c == '\n') {
        ev_long = line_over;
        ev_len = line_len;
        line_len = 0;
        line_over = 0;
        return 1;
    }
    if (line_over)
        return 0;
    if (line_len >= MAX_LINE) { /* 65th byte: discard up to the LF */
        line_over = 1;
        line_len = 0;
        return 0;
    }
    line[line_len++] = c;
    return 0;
}

static uint8_t ev_blank(void)
{
    uint8_t i;
    if (ev_long)
        return 0;
    for (i = 0; i < ev_len; i++)
        if (line[i] != ' ' && line[i] != '\t')
            return 0;
    return 1;
}

enum { FE_NONE, FE_TOO_LONG, FE_CHECKSUM, FE_NO_CHECKSUM, FE_BAD_N };

typedef struct {
    uint8_t err, from_host, has_n;
    uint32_t n;
    uint8_t ntok;                       /* tokens after the line number */
    uint8_t ts[MAX_TOKENS], tl[MAX_TOKENS];
    uint8_t es, el;                     /* token echoed by FE_BAD_N */
} frame_t;

static uint8_t is_digit(uint8_t c) { return c >= '0' && c <= '9'; }

/* framing checks: length, checksum, line number syntax (PROTOCOL.md 2.1-2.4) */
static void parse_frame(frame_t *f)
{
    uint8_t n = ev_len, body, i, star = 0xFF, nt = 0;

    memset(f, 0, sizeof *f);
    f->from_host = 1;
    if (ev_long) {
        f->err = FE_TOO_LONG;
        f->from_host = 0;
        return;
    }
    while (n && (line[n - 1] == ' ' || line[n - 1] == '\t'))
        n--;
    for (i = 0; i < n; i++)
        if (line[i] == '*') {
            star = i;
            break;
        }
    body = n;
    if (star != 0xFF) {
        uint8_t nd = n - star - 1, x = 0;
        uint16_t v = 0;
        if (nd < 1 || nd > 3)
            goto bad_checksum;
        for (i = star + 1; i < n; i++) {
            if (!is_digit(line[i]))
                goto bad_checksum;
            v = (uint16_t)(v * 10 + (line[i] - '0'));
        }
        for (i = 0; i < star; i++)
            x ^= line[i];
        if (v != x)
            goto bad_checksum;
        body = star;
    }
    i = 0;
    while (i < body) {
        uint8_t s;
        while (i < body && (line[i] == ' ' || line[i] == '\t'))
            i++;
        if (i >= body)
            break;
        s = i;
        while (i < body && line[i] != ' ' && line[i] != '\t')
            i++;
        if (nt < MAX_TOKENS) {
            f->ts[nt] = s;
            f->tl[nt] = i - s;
        }
        nt++;
    }
    if (nt && (line[f->ts[0]] == 'N' || line[f->ts[0]] == 'n') && f->tl[0] >= 2) {
        uint8_t s = f->ts[0], l = f->tl[0], ok = 1;
        uint32_t v = 0;
        for (i = 1; i < l; i++) {
            if (!is_digit(line[s + i])) {
                ok = 0;
                break;
            }
            if (i <= 9)
                v = v * 10 + (uint32_t)(line[s + i] - '0');
        }
        if (ok) {
            if (star == 0xFF) {
                f->err = FE_NO_CHECKSUM;
                return;
            }
            if (l - 1 > 9) {
                f->err = FE_BAD_N;
                f->es = s;
                f->el = l;
                return;
            }
            f->has_n = 1;
            f->n = v;
            nt--;
            for (i = 0; i + 1 < MAX_TOKENS; i++) {
                f->ts[i] = f->ts[i + 1];
                f->tl[i] = f->tl[i + 1];
            }
        }
    }
    f->ntok = nt;
    return;
bad_checksum:
    f->err = FE_CHECKSUM;
    f->from_host = 0;
}

static void r_frame_error(const frame_t *f)
{
    r_P(PSTR("error: "));
    switch (f->err) {
    case FE_TOO_LONG: r_P(PSTR("line too long")); break;
    case FE_CHECKSUM: r_P(PSTR("checksum")); break;
    case FE_NO_CHECKSUM: r_P(PSTR("line number without checksum")); break;
    default:
        r_P(PSTR("bad number "));
        r_echo(line + f->es, f->el);
        break;
    }
}

/* ------------------------------------------------------------------ arguments */

static uint8_t tok_ieq_P(const uint8_t *s, uint8_t n, const char *p)
{
    uint8_t i;
    for (i = 0; i < n; i++) {
        uint8_t c = s[i], k = pgm_read_byte(p + i);
        if (c >= 'a' && c <= 'z')
            c = (uint8_t)(c - 32);
        if (k >= 'a' && k <= 'z')
            k = (uint8_t)(k - 32);
        if (c != k || k == 0)
            return 0;
    }
    return pgm_read_byte(p + n) == 0;
}

/* [+-]?[0-9]{1,9} */
static uint8_t parse_int(const uint8_t *s, uint8_t n, int32_t *out)
{
    uint8_t i = 0, neg = 0;
    int32_t v = 0;
    if (n && (s[0] == '+' || s[0] == '-')) {
        neg = s[0] == '-';
        i = 1;
    }
    if (n - i < 1 || n - i > 9)
        return 0;
    for (; i < n; i++) {
        if (!is_digit(s[i]))
            return 0;
        v = v * 10 + (s[i] - '0');
    }
    *out = neg ? -v : v;
    return 1;
}

/* exactly 0 or 1 */
static uint8_t parse_bool(const uint8_t *s, uint8_t n, uint8_t *out)
{
    if (n != 1 || (s[0] != '0' && s[0] != '1'))
        return 0;
    *out = s[0] == '1';
    return 1;
}

/* ------------------------------------------------------------------ commands */

enum { C_PING, C_ID, C_MOVE, C_MOVEBY, C_WAIT, C_POS, C_ZERO, C_MOTOR, C_LASER, C_STOP,
       C_STATUS, C_SET, C_GET, C_SAVE, C_RESET, C_COUNT };

static const char n_ping[] PROGMEM = "PING";
static const char n_id[] PROGMEM = "ID";
static const char n_move[] PROGMEM = "MOVE";
static const char n_moveby[] PROGMEM = "MOVEBY";
static const char n_wait[] PROGMEM = "WAIT";
static const char n_pos[] PROGMEM = "POS";
static const char n_zero[] PROGMEM = "ZERO";
static const char n_motor[] PROGMEM = "MOTOR";
static const char n_laser[] PROGMEM = "LASER";
static const char n_stop[] PROGMEM = "STOP";
static const char n_status[] PROGMEM = "STATUS";
static const char n_set[] PROGMEM = "SET";
static const char n_get[] PROGMEM = "GET";
static const char n_save[] PROGMEM = "SAVE";
static const char n_reset[] PROGMEM = "RESET";

static const char *const cmd_names[C_COUNT] PROGMEM = {
    n_ping, n_id, n_move, n_moveby, n_wait, n_pos, n_zero, n_motor, n_laser, n_stop,
    n_status, n_set, n_get, n_save, n_reset,
};
/* argument count: low nibble minimum, high nibble maximum */
static const uint8_t cmd_args[C_COUNT] PROGMEM = {
    0x00, 0x00, 0x11, 0x11, 0x00, 0x00, 0x00, 0x11, 0x21, 0x00,
    0x00, 0x22, 0x11, 0x00, 0x00,
};

enum { S_STEPS_PER_DEG, S_SPEED, S_ACCEL, S_WATCHDOG_MS, S_LASERS, S_COUNT };
static const char k_spd[] PROGMEM = "steps_per_deg";
static const char k_speed[] PROGMEM = "speed";
static const char k_accel[] PROGMEM = "accel";
static const char k_wd[] PROGMEM = "watchdog_ms";
static const char k_lasers[] PROGMEM = "lasers";
static const char *const set_names[S_COUNT] PROGMEM = { k_spd, k_speed, k_accel, k_wd, k_lasers };
static const uint64_t set_high[3] PROGMEM = {
    0x40C3880000000000ULL, /* 10000 */
    0x40E1940000000000ULL, /* 36000 */
    0x412E848000000000ULL, /* 1000000 */
};

static uint8_t wait_pending, wait_numbered, wait_stopped, reset_pending;

static uint8_t lookup(const uint8_t *s, uint8_t n, const char *const *table, uint8_t count)
{
    uint8_t i;
    for (i = 0; i < count; i++)
        if (tok_ieq_P(s, n, (const char *)pgm_read_word(&table[i])))
            return i;
    return 0xFF;
}

static void emergency_stop(void)
{
    motion_halt();
    lasers_off();
    motor_enable(0);
}

/* floor(x * 2^32 / div) as a 32-bit step-rate parameter, at least 1 */
static uint32_t rate_q32(sd_t x, uint32_t div)
{
    uint64_t v = sd_floor_u64(sd_div(sd_ldexp(x, 32), sd_from_u64(div)));
    if (v > UINT32_MAX)
        return UINT32_MAX;
    return v ? (uint32_t)v : 1;
}

static void cmd_move(const uint8_t *arg, uint8_t len, uint8_t relative)
{
    sd_t deg, spd = settings.steps_per_deg, x;
    int32_t target, base;
    uint8_t big;

    if (!sd_parse((const char *)arg, len, &deg)) {
        r_P(PSTR("error: bad number "));
        r_echo(arg, len);
        return;
    }
    if (!motor_on) {
        r_P(PSTR("error: motor disabled"));
        return;
    }
    base = relative ? motion_target() : 0;
    x = sd_add(sd_from_i32(base), sd_mul(deg, spd));
    target = sd_round_half_away(x, MAX_TARGET_STEPS, &big);
    if (big) {
        r_P(PSTR("error: value out of range target"));
        return;
    }
    motion_move(target,
                rate_q32(sd_mul(settings.accel, spd), STEP_TICK_HZ * STEP_TICK_HZ),
                rate_q32(sd_mul(settings.speed, spd), STEP_TICK_HZ));
    r_P(PSTR("ok "));
    r_pos(target);
}

static void cmd_set(const uint8_t *ks, uint8_t kl, const uint8_t *vs, uint8_t vl, uint8_t key)
{
    int32_t iv = 0;
    sd_t dv = 0;
    uint8_t bad;

    if (key >= S_WATCHDOG_MS) {
        if (!parse_int(vs, vl, &iv))
            goto bad_number;
        if (key == S_WATCHDOG_MS)
            bad = iv < 0 || iv > 3600000L;
        else
            bad = iv < 1 || iv > MAX_LASERS;
    } else {
        uint64_t high;
        if (!sd_parse((const char *)vs, vl, &dv))
            goto bad_number;
        memcpy_P(&high, &set_high[key], sizeof high);
        bad = sd_cmp(dv, SD_ZERO) <= 0 || sd_cmp(dv, high) > 0;
    }
    (void)ks;
    (void)kl;
    if (bad) {
        r_P(PSTR("error: value out of range "));
        r_P((const char *)pgm_read_word(&set_names[key]));
        return;
    }
    switch (key) {
    case S_STEPS_PER_DEG:
        if (motion_moving()) {
            r_P(PSTR("error: moving"));
            return;
        }
        settings.steps_per_deg = dv;
        break;
    case S_SPEED: settings.speed = dv; break;
    case S_ACCEL: settings.accel = dv; break;
    case S_WATCHDOG_MS:
        settings.watchdog_ms = (uint32_t)iv;
        cli();
        wd_limit = (uint32_t)iv;
        sei();
        break;
    default:
        settings.lasers = (uint8_t)iv;
        lasers_set_mask(laser_mask & (uint8_t)((1 << iv) - 1));
        break;
    }
    r_P(PSTR("ok"));
    return;
bad_number:
    r_P(PSTR("error: bad number "));
    r_echo(vs, vl);
}

static void execute(const frame_t *f)
{
    const uint8_t *kw, *a0, *a1;
    uint8_t cmd, nargs, lim, l0, l1;

    if (f->ntok == 0) {
        r_P(PSTR("error: missing command"));
        return;
    }
    kw = line + f->ts[0];
    cmd = lookup(kw, f->tl[0], cmd_names, C_COUNT);
    if (cmd == 0xFF) {
        r_P(PSTR("error: unknown command "));
        r_echo(kw, f->tl[0]);
        return;
    }
    nargs = f->ntok - 1;
    lim = pgm_read_byte(&cmd_args[cmd]);
    if (nargs < (lim & 15)) {
        r_P(PSTR("error: missing argument"));
        return;
    }
    if (nargs > (lim >> 4)) {
        r_P(PSTR("error: too many arguments"));
        return;
    }
    a0 = line + f->ts[1];
    l0 = f->tl[1];
    a1 = line + f->ts[2];
    l1 = f->tl[2];

    switch (cmd) {
    case C_PING:
        r_P(PSTR("ok"));
        break;
    case C_ID:
        r_P(PSTR("ok name=" FW_NAME " version=" FW_VERSION " protocol=" PROTOCOL " lasers="));
        r_u32(settings.lasers);
        break;
    case C_MOVE:
    case C_MOVEBY:
        cmd_move(a0, l0, cmd == C_MOVEBY);
        break;
    case C_WAIT:
        wait_pending = 1;
        wait_numbered = f->has_n;
        wait_stopped = 0;
        wd_suspended = 1;
        break;
    case C_POS:
        r_P(PSTR("ok "));
        r_pos(motion_pos());
        break;
    case C_ZERO:
        if (motion_moving()) {
            r_P(PSTR("error: moving"));
            break;
        }
        motion_set_pos(0);
        r_P(PSTR("ok"));
        break;
    case C_MOTOR: {
        uint8_t on;
        if (!parse_bool(a0, l0, &on)) {
            r_P(PSTR("error: bad number "));
            r_echo(a0, l0);
            break;
        }
        if (!on)
            motion_halt(); /* a disabled driver ignores step pulses */
        motor_enable(on);
        r_P(PSTR("ok"));
        break;
    }
    case C_LASER: {
        int32_t idx;
        uint8_t on = 0;
        if (!parse_int(a0, l0, &idx)) {
            r_P(PSTR("error: bad number "));
            r_echo(a0, l0);
            break;
        }
        if (nargs == 2 && !parse_bool(a1, l1, &on)) {
            r_P(PSTR("error: bad number "));
            r_echo(a1, l1);
            break;
        }
        if (idx < 0 || idx >= settings.lasers) {
            r_P(PSTR("error: laser index out of range"));
            break;
        }
        if (nargs == 1) {
            r_P((laser_mask >> idx) & 1 ? PSTR("ok 1") : PSTR("ok 0"));
            break;
        }
        if (on)
            lasers_set_mask(laser_mask | (uint8_t)(1 << idx));
        else
            lasers_set_mask(laser_mask & (uint8_t)~(1 << idx));
        r_P(PSTR("ok"));
        break;
    }
    case C_STOP:
        emergency_stop();
        r_P(PSTR("ok"));
        break;
    case C_STATUS: {
        uint8_t i, m = laser_mask;
        r_P(PSTR("ok pos="));
        r_pos(motion_pos());
        r_P(motion_moving() ? PSTR(" moving=1 motor=") : PSTR(" moving=0 motor="));
        r_char(motor_on ? '1' : '0');
        r_P(PSTR(" lasers="));
        for (i = 0; i < settings.lasers; i++)
            r_char((m >> i) & 1 ? '1' : '0');
        break;
    }
    case C_SET:
    case C_GET: {
        uint8_t key = lookup(a0, l0, set_names, S_COUNT);
        if (key == 0xFF) {
            r_P(PSTR("error: unknown setting "));
            r_echo(a0, l0);
            break;
        }
        if (cmd == C_SET) {
            cmd_set(a0, l0, a1, l1, key);
            break;
        }
        r_P(PSTR("ok "));
        switch (key) {
        case S_STEPS_PER_DEG: r_decimal(settings.steps_per_deg); break;
        case S_SPEED: r_decimal(settings.speed); break;
        case S_ACCEL: r_decimal(settings.accel); break;
        case S_WATCHDOG_MS: r_u32(settings.watchdog_ms); break;
        default: r_u32(settings.lasers); break;
        }
        break;
    }
    case C_SAVE:
        settings_save();
        r_P(PSTR("ok"));
        break;
    default: /* C_RESET */
        reset_pending = 1;
        r_P(PSTR("ok"));
        break;
    }
}

/* ------------------------------------------------------------------ state machine */

static uint32_t last_n; /* number of the last accepted numbered line */

static void banner(void)
{
    uart_puts_P(PSTR("# " FW_NAME " " FW_VERSION " protocol " PROTOCOL "\n"));
}

/* power-up state; also what RESET does (PROTOCOL.md: RESET) */
static void restart(void)
{
    motion_halt();
    settings_load();
    cli();
    wd_limit = settings.watchdog_ms;
    idle_ms = 0;
    wd_suspended = 0;
    wd_fired = 0;
    sei();
    lasers_off();
    motor_enable(1);
    motion_set_pos(0);
    last_n = 0;
    have_last = 0;
    wait_pending = 0;
    reset_pending = 0;
    line_len = 0; /* a reset loses the partly received line */
    line_over = 0;
    banner();
}

/* a complete, non-blank line outside WAIT */
static void handle_line(void)
{
    frame_t f;

    parse_frame(&f);
    r_reset();
    if (f.err) {
        if (f.from_host)
            idle_reset();
        r_frame_error(&f);
        send_reply();
        return;
    }
    idle_reset();
    if (f.has_n && f.n != 0) {
        if (f.n == last_n) { /* resend after a lost reply: answer again, never re-execute */
            if (have_last)
                send_line(last_reply, last_len);
            return;
        }
        if (f.n != last_n + 1) {
            r_P(PSTR("error: line number expected "));
            r_u32(last_n + 1);
            send_reply();
            return;
        }
    }
    if (f.has_n) {
        last_n = f.n;
        have_last = 0;
    }
    execute(&f);
    if (wait_pending)
        return; /* answered when the motion ends (main loop) */
    if (reset_pending) {
        send_reply();
        restart();
        return;
    }
    if (f.has_n)
        remember_reply();
    send_reply();
}

enum { W_HOLD, W_DISCARD, W_STOP };

/* a line that completed while WAIT is pending */
static uint8_t examine_during_wait(void)
{
    frame_t f;
    uint8_t acceptable;

    parse_frame(&f);
    if (f.err)
        return W_HOLD;
    if (f.has_n && f.n != 0 && f.n == last_n && !have_last)
        return W_DISCARD; /* resend of the pending WAIT */
    acceptable = !f.has_n || f.n == 0 || f.n == last_n + 1;
    if (acceptable && f.ntok == 1 && tok_ieq_P(line + f.ts[0], f.tl[0], n_stop)) {
        emergency_stop();
        return W_STOP;
    }
    return W_HOLD;
}

static void finish_wait(void)
{
    r_reset();
    r_P(wait_stopped ? PSTR("error: stopped") : PSTR("ok"));
    cli();
    idle_ms = 0;
    wd_suspended = 0;
    sei();
    wait_pending = 0;
    if (wait_numbered)
        remember_reply();
    send_reply();
}

int main(void)
{
    static uint8_t held; /* the line in line[] was examined during WAIT and is kept */

    MCUSR = 0;
    wdt_disable();
    hw_init();
    motion_init();
    uart_init();
    set_sleep_mode(SLEEP_MODE_IDLE);
    sei();
    restart();
    wdt_enable(WDTO_2S); /* a hung firmware resets the board: lasers off */

    for (;;) {
        uint8_t c, busy;

        wdt_reset();
        if (wd_fired) {
            wd_fired = 0;
            uart_puts_P(PSTR("# watchdog: lasers off\n"));
        }
        while (!ev_ready && uart_getc(&c)) {
            if (assemble(c)) {
                if (ev_blank())
                    continue; /* blank lines are ignored completely */
                ev_ready = 1;
                held = 0;
            }
        }
        if (wait_pending) {
            if (wait_stopped || !motion_moving()) {
                finish_wait();
            } else if (ev_ready && !held) {
                uint8_t verdict = examine_during_wait();
                if (verdict == W_DISCARD) {
                    ev_ready = 0;
                } else {
                    held = 1;
                    if (verdict == W_STOP)
                        wait_stopped = 1;
                }
            }
        } else if (ev_ready) {
            handle_line();
            ev_ready = 0;
            held = 0;
        }

        cli();
        busy = wd_fired || (!ev_ready && uart_rx_pending())
            || (wait_pending ? (wait_stopped || !motion_moving() || (ev_ready && !held)) : ev_ready);
        if (busy) {
            sei();
            continue;
        }
        sleep_enable();
        sei();
        sleep_cpu();
        sleep_disable();
    }
}
