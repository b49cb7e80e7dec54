/* settings.c - settings with an EEPROM image: magic, layout version, size, CRC-16 */
#include "settings.h"

#include <avr/eeprom.h>
#include <stddef.h>
#include <string.h>
#include <util/crc16.h>

#define EE_MAGIC   0x5354u /* "TS" */
#define EE_VERSION 1

/* factory defaults (IEEE-754 bit patterns) */
#define DEF_STEPS_PER_DEG 0x4021C71C71C71C72ULL /* 3200/360 = 8.88888888888889 */
#define DEF_SPEED         0x4086800000000000ULL /* 720 */
#define DEF_ACCEL         0x40BC200000000000ULL /* 7200 */
#define DEF_WATCHDOG_MS   10000UL
#define DEF_LASERS        2

typedef struct {
    uint16_t magic;
    uint8_t version;
    uint8_t size;
    settings_t s;
    uint16_t crc;
} ee_image_t;

static ee_image_t EEMEM ee_image;

settings_t settings;

void settings_defaults(settings_t *s)
{
    s->steps_per_deg = DEF_STEPS_PER_DEG;
    s->speed = DEF_SPEED;
    s->accel = DEF_ACCEL;
    s->watchdog_ms = DEF_WATCHDOG_MS;
    s->lasers = DEF_LASERS;
}

static uint16_t image_crc(const ee_image_t *img)
{
    const uint8_t *p = (const uint8_t *)img;
    uint16_t crc = 0xFFFF;
    uint8_t i;
    for (i = 0; i < offsetof(ee_image_t, crc); i++)
        crc = _crc16_update(crc, p[i]);
    return crc;
}

static uint8_t in_range(sd_t v, uint64_t high)
{
    return sd_cmp(v, SD_ZERO) > 0 && sd_cmp(v, high) <= 0;
}

void settings_load(void)
{
    ee_image_t img;
    eeprom_read_block(&img, &ee_image, sizeof img);
    if (img.magic == EE_MAGIC && img.version == EE_VERSION && img.size == sizeof(settings_t)
        && img.crc == image_crc(&img)
        && in_range(img.s.steps_per_deg, 0x40C3880000000000ULL) /* 10000 */
        && in_range(img.s.speed, 0x40E1940000000000ULL)         /* 36000 */
        && in_range(img.s.accel, 0x412E848000000000ULL)         /* 1e6 */
        && img.s.watchdog_ms <= 3600000UL && img.s.lasers >= 1 && img.s.lasers <= 4) {
        settings = img.s;
    } else {
        settings_defaults(&settings);
    }
}

void settings_save(void)
{
    ee_image_t img;
    memset(&img, 0, sizeof img);
    img.magic = EE_MAGIC;
    img.version = EE_VERSION;
    img.size = sizeof(settings_t);
    img.s = settings;
    img.crc = image_crc(&img);
    eeprom_update_block(&img, &ee_image, sizeof img);
}
