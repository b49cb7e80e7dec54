/* uart.c - UART0 with receive and transmit ring buffers */
#include "uart.h"

#include <avr/interrupt.h>
#include <avr/io.h>
#include <avr/pgmspace.h>
#include <avr/sleep.h>

#define BAUD 115200UL
#define UBRR_VALUE ((F_CPU + 4 * BAUD) / (8 * BAUD) - 1) /* U2X: 16 at 16 MHz, +2.1 % */

#define RX_SIZE 128 /* powers of two */
#define TX_SIZE 128

static volatile uint8_t rx_buf[RX_SIZE];
static volatile uint8_t rx_head, rx_tail;
static volatile uint8_t tx_buf[TX_SIZE];
static volatile uint8_t tx_head, tx_tail;

void uart_init(void)
{
    UBRR0H = (uint8_t)(UBRR_VALUE >> 8);
    UBRR0L = (uint8_t)UBRR_VALUE;
    UCSR0A = (1 << U2X0);
    UCSR0C = (1 << UCSZ01) | (1 << UCSZ00); /* 8N1 */
    UCSR0B = (1 << RXEN0) | (1 << TXEN0) | (1 << RXCIE0);
}

ISR(USART_RX_vect)
{
    uint8_t c = UDR0;
    uint8_t next = (uint8_t)((rx_head + 1) & (RX_SIZE - 1));
    if (next != rx_tail) { /* else: overrun, the byte is lost (host breaks flow control) */
        rx_buf[rx_head] = c;
        rx_head = next;
    }
}

ISR(USART_UDRE_vect)
{
    uint8_t t = tx_tail;
    if (t == tx_head) {
        UCSR0B &= (uint8_t)~(1 << UDRIE0);
        return;
    }
    UDR0 = tx_buf[t];
    tx_tail = (uint8_t)((t + 1) & (TX_SIZE - 1));
}

uint8_t uart_rx_pending(void)
{
    return rx_head != rx_tail;
}

uint8_t uart_getc(uint8_t *c)
{
    uint8_t t = rx_tail;
    if (t == rx_head)
        return 0;
    *c = rx_buf[t];
    rx_tail = (uint8_t)((t + 1) & (RX_SIZE - 1));
    return 1;
}

void uart_putc(uint8_t c)
{
    uint8_t next = (uint8_t)((tx_head + 1) & (TX_SIZE - 1));
    cli();
    while (next == tx_tail) { /* full: sleep until the UDRE interrupt made room */
        sleep_enable();
        sei();
        sleep_cpu();
        sleep_disable();
        cli();
    }
    tx_buf[tx_head] = c;
    tx_head = next;
    UCSR0B |= (1 << UDRIE0);
    sei();
}

void uart_write(const char *s, uint8_t n)
{
    while (n--)
        uart_putc((uint8_t)*s++);
}

void uart_puts_P(const char *s)
{
    char c;
    while ((c = (char)pgm_read_byte(s++)) != 0)
        uart_putc((uint8_t)c);
}
