/* dbfw_controller.h: the exported controller as the board core calls it.
 *
 * dbfw_controller.c (generated with the controller) implements it on the controller's
 * public rig API, NAME_rig_set_aim / NAME_rig_reset / NAME_rig_step: any controller that
 * export-c writes with a rig step fits, whatever its algorithm. Both functions run in the
 * sample interrupt (dbfw_ctl_begin once, at ARM, in the main loop).
 */
#ifndef DBFW_CONTROLLER_H
#define DBFW_CONTROLLER_H

#include <stdint.h>

#include "dbfw_config.h"

#ifdef __cplusplus
extern "C" {
#endif

/* Before a move: aim at target (counts) and forget the controller's state (the first step
 * then assumes the rig is at rest). */
void dbfw_ctl_begin(const int32_t target[DBFW_N_COUNTERS]);

/* One sample: the counts latched at this tick in, the DAC command out (already within
 * DBFW_DAC_MIN..DBFW_DAC_MAX and the controller's own limit). 0 = ok; otherwise the
 * controller's error code, and the core commands 0 and ends the move. */
int dbfw_ctl_step(const int32_t counts[DBFW_N_COUNTERS], int16_t dac[DBFW_N_DAC]);

#ifdef __cplusplus
}
#endif

#endif /* DBFW_CONTROLLER_H */
