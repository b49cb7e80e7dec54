/* board.h - pin map of the supported boards (see firmware/BOARD.md).
 * Select with `make BOARD=cnc_shield` (default, -DBOARD_CNC_SHIELD) or
 * `make BOARD=zum` (-DBOARD_ZUM).  All pins are on ports B, C and D of the
 * ATmega328P; PD0/PD1 are the UART and are never touched here.
 */
#ifndef BOARD_H
#define BOARD_H

#include <avr/io.h>

#if defined(BOARD_CNC_SHIELD)
/* Arduino CNC shield v3 on an Uno: X axis driver, spindle/coolant pins as laser outputs */
#define BOARD_NAME "cnc_shield"
#define STEP_PORT PORTD
#define STEP_DDR  DDRD
#define STEP_BIT  2 /* D2  X.STEP */
#define DIR_PORT  PORTD
#define DIR_DDR   DDRD
#define DIR_BIT   5 /* D5  X.DIR */
#define EN_PORT   PORTB
#define EN_DDR    DDRB
#define EN_BIT    0 /* D8  EN (active low, all drivers) */
#define LASER0_PORT PORTB
#define LASER0_DDR  DDRB
#define LASER0_BIT  4 /* D12 SpnEn */
#define LASER1_PORT PORTB
#define LASER1_DDR  DDRB
#define LASER1_BIT  5 /* D13 SpnDir (also the Uno's LED) */
#define LASER2_PORT PORTC
#define LASER2_DDR  DDRC
#define LASER2_BIT  3 /* A3  CoolEn */
#define LASER3_PORT PORTC
#define LASER3_DDR  DDRC
#define LASER3_BIT  2 /* A2 */
#elif defined(BOARD_ZUM)
/* BQ ZUM BT-328 with the ZUM SCAN shield (Ciclop); check against the schematic */
#define BOARD_NAME "zum"
#define STEP_PORT PORTB
#define STEP_DDR  DDRB
#define STEP_BIT  4 /* D12 */
#define DIR_PORT  PORTB
#define DIR_DDR   DDRB
#define DIR_BIT   5 /* D13 */
#define EN_PORT   PORTD
#define EN_DDR    DDRD
#define EN_BIT    2 /* D2 (active low) */
#define LASER0_PORT PORTD
#define LASER0_DDR  DDRD
#define LASER0_BIT  3 /* D3 */
#define LASER1_PORT PORTD
#define LASER1_DDR  DDRD
#define LASER1_BIT  4 /* D4 */
#define LASER2_PORT PORTD
#define LASER2_DDR  DDRD
#define LASER2_BIT  5 /* D5 */
#define LASER3_PORT PORTD
#define LASER3_DDR  DDRD
#define LASER3_BIT  6 /* D6 */
#else
#error "define BOARD_CNC_SHIELD or BOARD_ZUM (make BOARD=cnc_shield|zum)"
#endif

#define STEP_HIGH() (STEP_PORT |= (1 << STEP_BIT))
#define STEP_LOW()  (STEP_PORT &= (uint8_t)~(1 << STEP_BIT))
#define DIR_POS()   (DIR_PORT |= (1 << DIR_BIT))   /* positive degrees: DIR high */
#define DIR_NEG()   (DIR_PORT &= (uint8_t)~(1 << DIR_BIT))
#define MOTOR_ON()  (EN_PORT &= (uint8_t)~(1 << EN_BIT)) /* A4988 ENABLE is active low */
#define MOTOR_OFF() (EN_PORT |= (1 << EN_BIT))

#endif
