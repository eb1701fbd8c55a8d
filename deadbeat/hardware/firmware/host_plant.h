/* host_plant.h: the "hardware" of the POSIX host build (port_posix.c): the exported plant
 * step behind the board's up/down counters and DAC.
 *
 * The plant's endpoint (the point its model is linearized about: the origin of a linear
 * model's error coordinates, the mechanical model's x* for a nonlinear one) reads as the
 * counts `origin`; at power-up the plant is at rest with its positions at the counts
 * `start`. Each counter reads the nearest whole count of its position, modulo
 * 2^DBFW_COUNTER_BITS. Floating point lives here, in the port, never in the core.
 */
#ifndef HOST_PLANT_H
#define HOST_PLANT_H

#include <stdint.h>

#include "dbfw_config.h"

/* The defaults (the export's aim for both). */
extern const double host_plant_default_origin[DBFW_N_COUNTERS];

/* Set where the endpoint reads and where the plant starts (NULL: keep), then reset. */
void host_plant_configure(const double *origin, const double *start);

/* Back to power-up: at rest, positions at `start`. */
void host_plant_reset(void);

/* One sample period under the command held; 0 = ok (the plant step's return code). */
int host_plant_step(const int16_t dac[DBFW_N_DAC]);

/* The counters now. Returns non-zero when a position is not finite or beyond 2^50 counts
 * (the plant diverged; the counter reads the clamped value). */
int host_plant_counters(uint16_t raw[DBFW_N_COUNTERS]);

/* "linear" or "nonlinear". */
const char *host_plant_kind(void);

#endif /* HOST_PLANT_H */
