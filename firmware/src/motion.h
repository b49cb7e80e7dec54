/* motion.h - stepper motion: trapezoidal profile generated in the Timer1 interrupt */
#ifndef MOTION_H
#define MOTION_H

#include <stdint.h>

#define STEP_TICK_HZ 20000UL /* step interrupt rate = highest step rate */

void motion_init(void);
/* Start or retarget a move to `target` (steps).  a_q: acceleration in
 * 2^-32 steps per tick^2, v_q: cruise speed in 2^-32 steps per tick. */
void motion_move(int32_t target, uint32_t a_q, uint32_t v_q);
/* Halt at once where the table is (no deceleration). */
void motion_halt(void);
int32_t motion_pos(void);
int32_t motion_target(void);
uint8_t motion_moving(void);
/* Set the position (only at rest). */
void motion_set_pos(int32_t steps);

#endif
