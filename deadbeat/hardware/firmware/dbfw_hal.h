/* dbfw_hal.h: what a port of the deadbeat board firmware implements (one file per board).
 *
 * The core (dbfw_core.c) speaks the rig protocol (docs/rig-protocol.md) and runs the
 * exported controller in the sample interrupt; it touches the hardware only through the
 * functions below. port_posix.c implements them on a POSIX host (a TCP socket as the
 * serial link, clock_nanosleep as the timer, the exported plant step as the hardware)
 * and is the worked example of a port.
 *
 * Contexts. The core has two kinds of entry points: dbfw_timer_isr(), called by the
 * periodic timer interrupt, and the main-loop functions (dbfw_serial_rx, dbfw_poll,
 * dbfw_link_lost, dbfw_shutdown). The main-loop functions enclose every access to state
 * the interrupt also uses in dbfw_hal_enter_critical()/dbfw_hal_exit_critical(); the
 * interrupt never calls them. Nothing here may allocate memory, and every function must
 * return in bounded time: none of them waits for the host.
 */
#ifndef DBFW_HAL_H
#define DBFW_HAL_H

#include <stdint.h>

#include "dbfw_config.h"

#ifdef __cplusplus
extern "C" {
#endif

/* Latch the hardware up/down counters: raw[i] in 0 .. 2^DBFW_COUNTER_BITS - 1. Called from
 * the sample interrupt and (READ, ZERO) from the main loop inside a critical section. */
void dbfw_hal_read_counters(uint16_t raw[DBFW_N_COUNTERS]);

/* Write the D/A converters; every value is already within DBFW_DAC_MIN..DBFW_DAC_MAX. */
void dbfw_hal_write_dac(const int16_t dac[DBFW_N_DAC]);

/* (Re)start the periodic timer: dbfw_timer_isr() every period_us microseconds, the first
 * call one period from now. Called at power-up and at every HELLO. 0 = started; any other
 * value: the board cannot keep that period (the core answers ERROR 5). */
int dbfw_hal_timer_start(uint32_t period_us);

/* Queue n bytes for the serial link: all of them, or none when fewer than n fit (return 0
 * when queued, non-zero when not). Never blocks: a frame that does not fit is dropped and
 * the host's retry (or, for a stream of samples, its acknowledgement) recovers. */
int dbfw_hal_serial_write(const uint8_t *data, uint16_t n);

/* How many bytes dbfw_hal_serial_write would accept now. */
uint16_t dbfw_hal_serial_room(void);

/* BYE (and, in host test builds, an injected fault) asks the link to close after the bytes
 * queued so far; a UART port that cannot close its line does nothing. */
void dbfw_hal_serial_close(void);

/* Mask the timer interrupt (enter) and unmask it (exit); not nested. */
void dbfw_hal_enter_critical(void);
void dbfw_hal_exit_critical(void);

/* Something the board did, for a log (DBFW_EV_*, two numbers and an ASCII text, possibly
 * empty, that says why). A board without a log implements it as nothing. */
void dbfw_hal_event(uint8_t event, int32_t a, int32_t b, const char *text);

#if DBFW_LOCKSTEP
/* Lock-step boards only (host test builds, hardware-in-the-loop benches without a clock):
 * advance the hardware by exactly one sample period under the command last written. */
void dbfw_hal_lockstep_advance(void);
#endif

#ifdef __cplusplus
}
#endif

#endif /* DBFW_HAL_H */
