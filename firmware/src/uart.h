/* uart.h - interrupt-driven UART0, 115200 8N1 */
#ifndef UART_H
#define UART_H

#include <stdint.h>

void uart_init(void);
/* 1 and the byte in *c if one was received */
uint8_t uart_getc(uint8_t *c);
uint8_t uart_rx_pending(void);
/* queue bytes for sending; sleeps while the transmit buffer is full */
void uart_putc(uint8_t c);
void uart_write(const char *s, uint8_t n);
void uart_puts_P(const char *progmem_s);

#endif
