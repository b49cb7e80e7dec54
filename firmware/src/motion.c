/* motion.c - trapezoidal step generation.
 *
 * Timer1 interrupts at STEP_TICK_HZ.  The velocity is v = k * a (k an
 * integer, a the acceleration per tick), so the distance needed to stop
 * from index k is B(k) = a * k * (k + 1) / 2, kept incrementally.  Every
 * tick picks the largest k' in {k + 1, k, k - 1} (k' <= kmax) with
 * B(k') <= the distance left to the target, adds v to a 32-bit phase and
 * emits a STEP pulse when the phase wraps.  This accelerates with `a`,
 * cruises at `kmax * a`, and brakes to rest exactly at the target; a new
 * target during a move is approached from the current velocity (braking
 * first, and reversing at rest, if needed).  Positions are whole steps.
 */
#include "motion.h"

#include <avr/interrupt.h>
#include <avr/io.h>
#include <util/atomic.h>

#include "board.h"

#define TICK_TOP ((uint16_t)(F_CPU / STEP_TICK_HZ - 1))

static volatile int32_t m_pos, m_target;
static volatile uint8_t m_moving;
static int8_t m_dir;          /* +1 or -1: direction of the current motion */
static uint32_t m_phase;      /* fraction of a step travelled, 2^-32 steps */
static uint32_t m_vel;        /* k * a, 2^-32 steps per tick */
static uint32_t m_acc;        /* 2^-32 steps per tick^2 */
static uint32_t m_k, m_kmax;
static uint64_t m_brake;      /* B(k), 2^-32 steps */

static inline void timer_start(void)
{
    TCNT1 = 0;
    TIFR1 = (1 << OCF1A);
    TIMSK1 |= (1 << OCIE1A);
    TCCR1B = (1 << WGM12) | (1 << CS10); /* CTC, clk/1 */
}

static inline void timer_stop(void)
{
    TIMSK1 &= (uint8_t)~(1 << OCIE1A);
    TCCR1B = (1 << WGM12); /* clock stopped */
}

void motion_init(void)
{
    STEP_DDR |= (1 << STEP_BIT);
    DIR_DDR |= (1 << DIR_BIT);
    STEP_LOW();
    DIR_POS();
    TCCR1A = 0;
    OCR1A = TICK_TOP;
    timer_stop();
    m_pos = m_target = 0;
    m_moving = 0;
}

static inline void set_dir(int8_t d)
{
    m_dir = d;
    if (d > 0)
        DIR_POS();
    else
        DIR_NEG();
}

/* a 64-bit value as two 32-bit words (little-endian) */
typedef union {
    uint64_t u;
    struct {
        uint32_t lo, hi;
    } p;
} u64w_t;

ISR(TIMER1_COMPA_vect)
{
    int32_t r = m_target - m_pos, dh;
    uint32_t k = m_k, v = m_vel, a = m_acc, ph = m_phase, dl, nl, nh;
    uint8_t fit_next, fit_now; /* B(k + 1) <= distance left, B(k) <= distance left */
    u64w_t b;

    /* All 64-bit arithmetic is done on 32-bit words: avr-gcc's 64-bit add,
     * subtract and compare (libgcc calls) cost nearly the whole tick (800
     * cycles at 20 kHz) and starved the main loop, so that no line was
     * answered while the table braked (for minutes, after a retarget behind
     * it with a small acceleration). */
    b.u = m_brake;
    if (m_dir < 0)
        r = -r;
    /* distance left: r steps less the phase, 2^-32 steps, as (dh, dl) */
    dh = ph ? r - 1 : r;
    dl = -ph;
    /* B(k + 1) = b + v + a as (nh, nl); b < 2^63, so nh does not overflow */
    nl = b.p.lo + v;
    nh = b.p.hi + (nl < v);
    nl += a;
    nh += (nl < a);
    if (dh < 0) {
        fit_next = fit_now = 0;
    } else {
        uint32_t uh = (uint32_t)dh;
        fit_next = nh < uh || (nh == uh && nl <= dl);
        fit_now = b.p.hi < uh || (b.p.hi == uh && b.p.lo <= dl);
    }

    if (k < m_kmax && fit_next) {
        k++;
        b.p.lo = nl;
        b.p.hi = nh;
        v += a;
    } else if (k > 0 && k <= m_kmax && fit_now) {
        /* cruise */
    } else if (k > 0) {
        b.p.hi -= (b.p.lo < v);
        b.p.lo -= v;
        v -= a;
        k--;
    } else if (r > 0) {
        k = 1; /* creep over the last fraction of a step */
        v = a;
        b.u = a;
    }

    if (k == 0) {
        if (r == 0) {
            m_phase = 0;
            m_moving = 0;
            timer_stop();
        } else if (r < 0) { /* overshot (retarget): reverse at rest */
            m_phase = 0;
            set_dir((int8_t)-m_dir); /* the next step comes a tick later */
        }
    } else {
        uint32_t p = m_phase + v;
        if (p < m_phase) {
            STEP_HIGH();
            m_pos += m_dir;
            __builtin_avr_delay_cycles(40); /* 2.5 us pulse (A4988: >= 1 us) */
            STEP_LOW();
        }
        m_phase = p;
    }
    m_k = k;
    m_vel = v;
    m_brake = b.u;
}

void motion_move(int32_t target, uint32_t a_q, uint32_t v_q)
{
    uint32_t kmax;

    if (a_q == 0)
        a_q = 1;
    if (v_q < a_q)
        v_q = a_q;
    kmax = v_q / a_q;
    ATOMIC_BLOCK(ATOMIC_RESTORESTATE) {
        if (m_moving) {
            if (a_q != m_acc) { /* keep the velocity, re-expressed in the new acceleration */
                uint32_t k = m_vel / a_q;
                m_k = k;
                m_vel = k * a_q;
                m_brake = ((uint64_t)m_vel * ((uint64_t)k + 1)) >> 1;
                m_acc = a_q;
            }
            m_kmax = kmax;
            m_target = target;
        } else if (target != m_pos) {
            m_target = target;
            m_acc = a_q;
            m_kmax = kmax;
            m_k = 0;
            m_vel = 0;
            m_brake = 0;
            m_phase = 0;
            set_dir(target > m_pos ? 1 : -1);
            m_moving = 1;
            timer_start();
        } else {
            m_target = target;
        }
    }
}

void motion_halt(void)
{
    ATOMIC_BLOCK(ATOMIC_RESTORESTATE) {
        timer_stop();
        m_moving = 0;
        m_target = m_pos;
        m_k = 0;
        m_vel = 0;
        m_brake = 0;
        m_phase = 0;
    }
}

int32_t motion_pos(void)
{
    int32_t p;
    ATOMIC_BLOCK(ATOMIC_RESTORESTATE) { p = m_pos; }
    return p;
}

int32_t motion_target(void)
{
    int32_t t;
    ATOMIC_BLOCK(ATOMIC_RESTORESTATE) { t = m_target; }
    return t;
}

uint8_t motion_moving(void)
{
    return m_moving;
}

void motion_set_pos(int32_t steps)
{
    ATOMIC_BLOCK(ATOMIC_RESTORESTATE) {
        m_pos = steps;
        m_target = steps;
    }
}
