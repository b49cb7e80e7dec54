/* sdouble.h - a small software IEEE-754 binary64 ("double") for the AVR.
 *
 * avr-gcc 5 has 32-bit doubles only.  The protocol reference (a Python
 * program) computes targets and positions in binary64, so this module
 * reproduces those operations bit for bit: add, mul and div are correctly
 * rounded (round to nearest, ties to even), parsing is exact for inputs of
 * up to 19 significant digits with a decimal exponent within +-22 (the
 * common case; longer inputs are truncated to 19 digits), and formatting
 * with a fixed number of decimals is exact (like printf "%.Nf").
 * Denormals, infinities and NaN are not needed and not supported
 * (underflow flushes to zero).
 *
 * Values are kept as their IEEE bit patterns in a uint64_t.
 */
#ifndef SDOUBLE_H
#define SDOUBLE_H

#include <stdint.h>

typedef uint64_t sd_t;

#define SD_SIGN   0x8000000000000000ULL
#define SD_ZERO   0x0000000000000000ULL
#define SD_HALF   0x3FE0000000000000ULL /* 0.5 */

sd_t sd_from_u64(uint64_t v);
sd_t sd_from_i32(int32_t v);
sd_t sd_add(sd_t a, sd_t b);
sd_t sd_mul(sd_t a, sd_t b);
sd_t sd_div(sd_t a, sd_t b);
sd_t sd_ldexp(sd_t a, int16_t e);
/* -1, 0 or 1; +0 and -0 compare equal */
int8_t sd_cmp(sd_t a, sd_t b);
static inline sd_t sd_neg(sd_t a) { return a ^ SD_SIGN; }
/* floor of a value >= 0, saturating at UINT64_MAX */
uint64_t sd_floor_u64(sd_t a);
/* Python's floor(x + 0.5) / -floor(-x + 0.5); *big set when |result| > limit */
int32_t sd_round_half_away(sd_t x, uint32_t limit, uint8_t *big);
/* Parse s[0..n) matching [+-]?([0-9]+(\.[0-9]*)?|\.[0-9]+); 1 if ok */
uint8_t sd_parse(const char *s, uint8_t n, sd_t *out);
/* Exact "%.{dec}f" of x into out (at most cap-1 chars + NUL); returns length */
uint8_t sd_format(sd_t x, uint8_t dec, char *out, uint8_t cap);

#endif
