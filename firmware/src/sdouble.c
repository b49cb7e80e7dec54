/* sdouble.c - software binary64 arithmetic, see sdouble.h */
#include "sdouble.h"

#include <string.h>

#define MANT_MASK 0x000FFFFFFFFFFFFFULL
#define HIDDEN    0x0010000000000000ULL

typedef struct {
    uint8_t neg;
    int16_t e;   /* value = m * 2^e */
    uint64_t m;  /* 0 means zero */
} unp_t;

static void unpack(sd_t x, unp_t *u)
{
    uint16_t be = (uint16_t)(x >> 52) & 0x7FF;
    u->neg = (uint8_t)(x >> 63);
    if (be == 0) {
        u->m = 0;
        u->e = 0;
        return;
    }
    u->m = (x & MANT_MASK) | HIDDEN;
    u->e = (int16_t)be - 1075;
}

static uint8_t bitlen64(uint64_t v)
{
    uint8_t n = 64;
    if (v == 0)
        return 0;
    if (!(v >> 32)) { n -= 32; v <<= 32; }
    if (!(v >> 48)) { n -= 16; v <<= 16; }
    if (!(v >> 56)) { n -= 8; v <<= 8; }
    while (!(v >> 63)) { n--; v <<= 1; }
    return n;
}

/* Round m * 2^e (plus a fraction below m's last bit if sticky) to binary64. */
static sd_t pack(uint8_t neg, uint64_t m, int16_t e, uint8_t sticky)
{
    uint64_t sign = neg ? SD_SIGN : 0;
    uint8_t len;
    int16_t be;

    if (m == 0)
        return sign;
    len = bitlen64(m);
    if (len > 53) {
        uint8_t sh = len - 53;
        uint64_t rem = m & ((1ULL << sh) - 1);
        uint64_t half = 1ULL << (sh - 1);
        m >>= sh;
        e += sh;
        if (rem > half || (rem == half && (sticky || (m & 1)))) {
            m++;
            if (m >> 53) {
                m >>= 1;
                e++;
            }
        }
    } else if (len < 53) {
        m <<= (53 - len);
        e -= (53 - len);
    }
    be = e + 1075;
    if (be <= 0)
        return sign; /* underflow: flush to zero */
    if (be >= 2047)
        return sign | 0x7FF0000000000000ULL;
    return sign | ((uint64_t)be << 52) | (m & MANT_MASK);
}

sd_t sd_from_u64(uint64_t v) { return pack(0, v, 0, 0); }

sd_t sd_from_i32(int32_t v)
{
    if (v < 0)
        return pack(1, (uint64_t)(-(int64_t)v), 0, 0);
    return pack(0, (uint64_t)v, 0, 0);
}

sd_t sd_ldexp(sd_t a, int16_t k)
{
    unp_t u;
    unpack(a, &u);
    return pack(u.neg, u.m, u.e + k, 0);
}

sd_t sd_add(sd_t a, sd_t b)
{
    unp_t x, y, t;
    uint64_t ma, mb, m;
    uint8_t sticky = 0;
    uint16_t d;

    unpack(a, &x);
    unpack(b, &y);
    if (!x.m) {
        if (!y.m)
            return (x.neg && y.neg) ? SD_SIGN : SD_ZERO;
        return b;
    }
    if (!y.m)
        return a;
    if (x.e < y.e || (x.e == y.e && x.m < y.m)) {
        t = x;
        x = y;
        y = t;
    }
    ma = x.m << 3;
    mb = y.m << 3;
    d = (uint16_t)(x.e - y.e);
    if (d) {
        if (d > 60) {
            mb = 0;
            sticky = 1;
        } else {
            sticky = (mb & ((1ULL << d) - 1)) != 0;
            mb >>= d;
        }
    }
    if (x.neg == y.neg) {
        m = ma + mb;
    } else {
        m = ma - mb;
        if (sticky)
            m -= 1; /* the true value lies in (m, m + 1) */
        if (m == 0 && !sticky)
            return SD_ZERO;
    }
    return pack(x.neg, m, x.e - 3, sticky);
}

/* Round a * b * 2^e to binary64 (exact 128-bit product). */
static sd_t mul_u64(uint8_t neg, uint64_t a, uint64_t b, int16_t e)
{
    uint32_t a0 = (uint32_t)a, a1 = (uint32_t)(a >> 32);
    uint32_t b0 = (uint32_t)b, b1 = (uint32_t)(b >> 32);
    uint64_t p00 = (uint64_t)a0 * b0;
    uint64_t p01 = (uint64_t)a0 * b1;
    uint64_t mid = p01 + (uint64_t)a1 * b0;
    uint64_t c1 = mid < p01 ? (1ULL << 32) : 0;
    uint64_t lo = p00 + (mid << 32);
    uint64_t hi = (uint64_t)a1 * b1 + (mid >> 32) + c1 + (lo < p00);
    uint8_t sh = bitlen64(hi), sticky = 0;
    uint64_t m = lo;
    if (sh) {
        m = (hi << (64 - sh)) | (lo >> sh);
        sticky = (lo & ((1ULL << sh) - 1)) != 0;
    }
    return pack(neg, m, e + sh, sticky);
}

sd_t sd_mul(sd_t a, sd_t b)
{
    unp_t x, y;
    uint8_t neg;

    unpack(a, &x);
    unpack(b, &y);
    neg = x.neg ^ y.neg;
    if (!x.m || !y.m)
        return neg ? SD_SIGN : SD_ZERO;
    return mul_u64(neg, x.m, y.m, x.e + y.e);
}

sd_t sd_div(sd_t a, sd_t b)
{
    unp_t x, y;
    uint8_t neg, i;
    uint64_t r, d, q = 0;
    int16_t e;

    unpack(a, &x);
    unpack(b, &y);
    neg = x.neg ^ y.neg;
    if (!x.m)
        return neg ? SD_SIGN : SD_ZERO;
    if (!y.m)
        return (neg ? SD_SIGN : 0) | 0x7FF0000000000000ULL;
    r = x.m;
    d = y.m;
    e = x.e - y.e;
    if (r < d) {
        r <<= 1;
        e--;
    }
    for (i = 0; i < 55; i++) {
        q <<= 1;
        if (r >= d) {
            r -= d;
            q |= 1;
        }
        r <<= 1;
    }
    return pack(neg, q, e - 54, r != 0);
}

static int64_t order_key(sd_t a)
{
    if ((a << 1) == 0)
        return 0;
    if (a >> 63)
        return -(int64_t)(a & ~SD_SIGN);
    return (int64_t)a;
}

int8_t sd_cmp(sd_t a, sd_t b)
{
    int64_t ka = order_key(a), kb = order_key(b);
    return ka < kb ? -1 : ka > kb;
}

uint64_t sd_floor_u64(sd_t a)
{
    unp_t u;
    unpack(a, &u);
    if (!u.m || u.neg)
        return 0;
    if (u.e >= 0)
        return u.e > 11 ? UINT64_MAX : u.m << u.e;
    if (u.e <= -64)
        return 0;
    return u.m >> (-u.e);
}

int32_t sd_round_half_away(sd_t x, uint32_t limit, uint8_t *big)
{
    uint8_t neg = (x >> 63) && (x << 1) != 0; /* -0.0 >= 0 in Python */
    uint64_t f = sd_floor_u64(sd_add(neg ? sd_neg(x) : x, SD_HALF));
    if (f > limit) {
        *big = 1;
        return 0;
    }
    *big = 0;
    return neg ? -(int32_t)f : (int32_t)f;
}

static uint64_t pow5(uint8_t k)
{
    uint64_t p = 1;
    while (k--)
        p *= 5;
    return p;
}

/* 10^k as a double, exact for k <= 22 */
static sd_t pow10_sd(uint8_t k)
{
    return sd_ldexp(sd_from_u64(pow5(k)), k);
}

/* Round m / 10^k = (m / 5^k) * 2^-k to binary64, exactly (1 <= k <= 27). */
static sd_t div_pow10(uint8_t neg, uint64_t m, uint8_t k)
{
    uint64_t d = pow5(k), r = 0, q = 0;
    int16_t e = -(int16_t)k;
    uint8_t i;
    for (i = 0; i < 64; i++) {
        r = (r << 1) | (m >> 63);
        m <<= 1;
        q <<= 1;
        if (r >= d) {
            r -= d;
            q |= 1;
        }
    }
    while (!(q >> 62)) {
        r <<= 1;
        q <<= 1;
        e--;
        if (r >= d) {
            r -= d;
            q |= 1;
        }
    }
    return pack(neg, q, e, r != 0);
}

uint8_t sd_parse(const char *s, uint8_t n, sd_t *out)
{
    uint8_t i = 0, neg = 0, ndig = 0, nsig = 0, full = 0, frac = 0;
    uint8_t pend = 0;   /* zeros seen after the last kept nonzero digit */
    int16_t e = 0;      /* value = m * 10^e (pending zeros added at the end) */
    uint64_t m = 0;
    sd_t x;

    if (i < n && (s[i] == '+' || s[i] == '-'))
        neg = s[i++] == '-';
    for (; i < n; i++) {
        char c = s[i];
        uint8_t d;
        if (c == '.') {
            if (frac)
                return 0;
            frac = 1;
            continue;
        }
        if (c < '0' || c > '9')
            return 0;
        d = (uint8_t)(c - '0');
        ndig++;
        if (frac)
            e--;
        if (full) {
            e++; /* digit dropped: the kept ones are worth ten times more */
            continue;
        }
        if (d == 0) {
            if (m != 0)
                pend++;
            continue;
        }
        if (nsig + pend + 1 > 19) {
            full = 1;
            e += pend + 1;
            pend = 0;
            continue;
        }
        while (pend) {
            m *= 10;
            pend--;
            nsig++;
        }
        m = m * 10 + d;
        nsig++;
    }
    if (ndig == 0)
        return 0;
    e += pend;
    if (m == 0) {
        *out = neg ? SD_SIGN : SD_ZERO;
        return 1;
    }
    if (e == 0) {
        x = sd_from_u64(m);
    } else if (e > 0 && e <= 27) {
        x = mul_u64(0, m, pow5((uint8_t)e), e);
    } else if (e < 0 && e >= -27) {
        x = div_pow10(0, m, (uint8_t)-e);
    } else { /* far outside every range the protocol uses: approximate */
        x = sd_from_u64(m);
        while (e > 22) {
            x = sd_mul(x, pow10_sd(22));
            e -= 22;
        }
        while (e < -22) {
            x = sd_div(x, pow10_sd(22));
            e += 22;
        }
        if (e > 0)
            x = sd_mul(x, pow10_sd((uint8_t)e));
        else if (e < 0)
            x = sd_div(x, pow10_sd((uint8_t)-e));
    }
    *out = neg ? sd_neg(x) : x;
    return 1;
}

/* ---- exact fixed-point formatting with a little bignum (16-bit limbs) ---- */

#define NW 26 /* 416 bits */

static void big_mul_small(uint16_t *w, uint8_t *n, uint16_t k)
{
    uint32_t carry = 0;
    uint8_t i;
    for (i = 0; i < *n; i++) {
        uint32_t t = (uint32_t)w[i] * k + carry;
        w[i] = (uint16_t)t;
        carry = t >> 16;
    }
    if (carry && *n < NW)
        w[(*n)++] = (uint16_t)carry;
}

static uint8_t big_bit(const uint16_t *w, uint8_t n, uint16_t bit)
{
    uint16_t word = bit >> 4;
    if (word >= n)
        return 0;
    return (w[word] >> (bit & 15)) & 1;
}

static uint8_t big_any_below(const uint16_t *w, uint8_t n, uint16_t bit)
{
    uint16_t word = bit >> 4, i;
    for (i = 0; i < word && i < n; i++)
        if (w[i])
            return 1;
    if (word < n && (w[word] & ((1u << (bit & 15)) - 1)))
        return 1;
    return 0;
}

static void big_shr(uint16_t *w, uint8_t *n, uint16_t s)
{
    uint16_t ws = s >> 4;
    uint8_t bs = s & 15, i;
    if (ws >= *n) {
        *n = 0;
        return;
    }
    for (i = 0; i + ws < *n; i++) {
        uint32_t v = w[i + ws];
        if (i + ws + 1 < *n)
            v |= (uint32_t)w[i + ws + 1] << 16;
        w[i] = (uint16_t)(v >> bs);
    }
    *n -= (uint8_t)ws;
}

static void big_shl(uint16_t *w, uint8_t *n, uint16_t s)
{
    uint16_t ws = s >> 4;
    uint8_t bs = s & 15;
    int16_t j, top;
    if (*n == 0)
        return;
    if (*n + ws + 1 > NW)
        ws = NW - 1 - *n; /* out of range: cannot happen for the values printed */
    top = (int16_t)(*n + ws);
    for (j = top; j >= 0; j--) {
        int16_t src = j - (int16_t)ws;
        uint16_t v = 0;
        if (src >= 0 && src < *n)
            v = (uint16_t)(w[src] << bs);
        if (bs && src - 1 >= 0 && src - 1 < *n)
            v |= (uint16_t)(w[src - 1] >> (16 - bs));
        w[j] = v;
    }
    *n = (uint8_t)(top + 1);
    while (*n && !w[*n - 1])
        (*n)--;
}

static void big_add1(uint16_t *w, uint8_t *n)
{
    uint8_t i;
    for (i = 0; i < *n; i++)
        if (++w[i])
            return;
    if (*n < NW)
        w[(*n)++] = 1;
}

static uint16_t big_divmod(uint16_t *w, uint8_t *n, uint16_t dv)
{
    uint32_t r = 0;
    int8_t i;
    for (i = (int8_t)*n - 1; i >= 0; i--) {
        r = (r << 16) | w[i];
        w[i] = (uint16_t)(r / dv);
        r %= dv;
    }
    while (*n && !w[*n - 1])
        (*n)--;
    return (uint16_t)r;
}

uint8_t sd_format(sd_t x, uint8_t dec, char *out, uint8_t cap)
{
    uint16_t w[NW];
    char dig[NW * 5 + 8];
    uint8_t n = 4, nd = 0, len = 0, i, k;
    int16_t s;
    unp_t u;

    unpack(x, &u);
    memset(w, 0, sizeof w);
    for (i = 0; i < 4; i++)
        w[i] = (uint16_t)(u.m >> (16 * i));
    while (n && !w[n - 1])
        n--;
    for (i = 0; i < dec; i++)
        big_mul_small(w, &n, 5);
    s = u.e + dec;
    if (!u.m) {
        n = 0;
    } else if (s >= 0) {
        big_shl(w, &n, (uint16_t)s);
    } else {
        uint16_t sh = (uint16_t)(-s);
        uint8_t half = big_bit(w, n, sh - 1);
        uint8_t below = big_any_below(w, n, sh - 1);
        big_shr(w, &n, sh);
        while (n && !w[n - 1])
            n--;
        if (half && (below || (n && (w[0] & 1))))
            big_add1(w, &n);
    }
    while (n) {
        uint16_t r = big_divmod(w, &n, 10000);
        for (k = 0; k < 4; k++) {
            dig[nd++] = (char)('0' + r % 10);
            r /= 10;
        }
    }
    while (nd > dec + 1 && dig[nd - 1] == '0')
        nd--;
    while (nd < dec + 1)
        dig[nd++] = '0';
    if (u.neg && len + 1 < cap)
        out[len++] = '-';
    for (i = nd; i > 0; i--) {
        if (i == dec && len + 1 < cap)
            out[len++] = '.';
        if (len + 1 < cap)
            out[len++] = dig[i - 1];
    }
    out[len] = 0;
    return len;
}
