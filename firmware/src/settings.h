/* settings.h - the protocol's settings (PROTOCOL.md section 7) and their EEPROM copy */
#ifndef SETTINGS_H
#define SETTINGS_H

#include <stdint.h>

#include "sdouble.h"

typedef struct {
    sd_t steps_per_deg; /* binary64, like the reference implementation */
    sd_t speed;
    sd_t accel;
    uint32_t watchdog_ms;
    uint8_t lasers;
} settings_t;

extern settings_t settings;

void settings_defaults(settings_t *s);
/* Load the saved settings; factory defaults if the EEPROM is blank or corrupt. */
void settings_load(void);
void settings_save(void);

#endif
