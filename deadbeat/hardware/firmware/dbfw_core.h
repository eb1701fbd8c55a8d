/* dbfw_core.h: the deadbeat board firmware core, portable C99.
 *
 * It speaks the rig protocol of docs/rig-protocol.md, versions 1, 2 and 3: framing and
 * CRC-16, sequence numbers and the retry cache, the version handshake, the watchdog that
 * commands 0, 32-bit counts extended from the hardware counters at every sample tick, DAC
 * limiting, and (version 3) the on-board move, which runs the exported controller in the
 * sample interrupt and streams every sample back. The protocol path (everything but the
 * controller's own step) uses integers only, allocates nothing, and takes a bounded time
 * per call. A port implements dbfw_hal.h and calls the entry points below.
 */
#ifndef DBFW_CORE_H
#define DBFW_CORE_H

#include <stdint.h>

#include "dbfw_config.h"

#ifdef __cplusplus
extern "C" {
#endif

/* ---- the wire ---------------------------------------------------------------------- */
#define DBFW_PROTOCOL_MAX 3      /* the newest protocol version the core speaks */
#define DBFW_MAX_PAYLOAD 255
#define DBFW_MAX_FRAME 262       /* sync 2, type, seq, len, payload 255, crc 2 */
#define DBFW_MIN_FRAME 7

/* Frame types: requests, replies (0x80 | request), ERROR, and the stream of an on-board
 * move (SAMPLE, sent by the board unasked). */
#define DBFW_T_HELLO 0x01u
#define DBFW_T_EXCHANGE 0x02u
#define DBFW_T_READ 0x03u
#define DBFW_T_ZERO 0x04u
#define DBFW_T_SAFE 0x05u
#define DBFW_T_STATUS 0x06u
#define DBFW_T_BYE 0x07u
#define DBFW_T_ARM 0x08u   /* version 3 */
#define DBFW_T_ACK 0x09u   /* version 3, not answered */
#define DBFW_T_REPLY 0x80u
#define DBFW_T_ERROR 0x7Fu
#define DBFW_T_SAMPLE 0x90u /* version 3, board to host */

/* Status bits of COUNTS, STATUS and SAMPLE. */
#define DBFW_S_WATCHDOG 0x01u
#define DBFW_S_LATE 0x02u
#define DBFW_S_SAFE 0x04u

/* ERROR codes. */
#define DBFW_E_VERSION 1u
#define DBFW_E_FRAME 2u
#define DBFW_E_COMMAND 3u
#define DBFW_E_NOT_READY 4u
#define DBFW_E_SAMPLE_TIME 5u
#define DBFW_E_BUSY 6u
#define DBFW_E_ON_BOARD 7u /* version 3: no controller, or a move is running */

/* HELLO reply flags. */
#define DBFW_F_CLOCKED 0x01u
#define DBFW_F_LOCKSTEP 0x02u
#define DBFW_F_ON_BOARD 0x04u /* version 3: the board runs a controller (hash non-zero) */

/* How an on-board move ended (SAMPLE's end byte; 0 while it runs). */
#define DBFW_END_RUNNING 0u
#define DBFW_END_SETTLED 1u    /* settled for settle_samples in a row */
#define DBFW_END_DONE 2u       /* max_samples ran */
#define DBFW_END_TRAVEL 3u     /* a counter left the travel limit (detail: which) */
#define DBFW_END_WATCHDOG 4u   /* the host fell silent */
#define DBFW_END_SAFE 5u       /* the host sent SAFE (or HELLO) */
#define DBFW_END_CONTROLLER 6u /* the controller's step failed (detail: its return code) */
#define DBFW_END_BEHIND 7u     /* the host acknowledged too few samples to keep up */

/* Samples of an on-board move the board keeps for the host to ask again (lost frames). */
#define DBFW_HISTORY 64u

/* ---- frames (also for ports that arbitrate several links, see port_posix.c) ----------- */
typedef struct {
    uint8_t type;
    uint8_t seq;
    uint8_t len;
    uint8_t crc_ok; /* 0: the checksum failed (type, seq, payload may be noise) */
    const uint8_t *payload; /* valid during the callback only */
} dbfw_frame;

typedef void (*dbfw_frame_fn)(void *ctx, const dbfw_frame *frame);

/* The receiver of docs/rig-protocol.md: bytes before a sync pattern are skipped; a frame
 * whose CRC fails is reported and scanning resumes at the byte after its sync; while a
 * header waits for the bytes it claims, a later complete frame with a valid CRC shows it
 * to be false and decoding goes on from there. Per byte: at most one frame reported, and
 * at most DBFW_MAX_FRAME / 2 checksums (line noise full of sync patterns). */
typedef struct {
    uint8_t buf[DBFW_MAX_FRAME];
    uint16_t len;
    uint8_t rescan;
} dbfw_decoder;

void dbfw_decoder_init(dbfw_decoder *d);
void dbfw_decoder_push(dbfw_decoder *d, uint8_t byte, dbfw_frame_fn fn, void *ctx);

/* CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF; check value 0x29B1). */
uint16_t dbfw_crc16(const uint8_t *data, uint16_t n);

/* Encode one frame into out; returns its length (7 + len). */
uint16_t dbfw_encode_frame(uint8_t type, uint8_t seq, const uint8_t *payload, uint8_t len,
                           uint8_t out[DBFW_MAX_FRAME]);

/* ---- the board ----------------------------------------------------------------------- */
typedef struct {
    uint8_t max_version; /* newest protocol version spoken, 1..DBFW_PROTOCOL_MAX (0: newest) */
    uint8_t lockstep;    /* DBFW_LOCKSTEP builds: no clock, one sample per EXCHANGE */
} dbfw_options;

/* Power-up: the command is 0, the counters extended from their present values. */
void dbfw_init(const dbfw_options *options);

/* Main loop: bytes received on the serial link, in order. Frames are executed as they
 * complete (each inside a critical section); replies go out through dbfw_hal_serial_write. */
void dbfw_serial_rx(const uint8_t *data, uint16_t n);

/* The periodic timer's interrupt: latch and extend the counters, run the watchdog, answer
 * an EXCHANGE waiting for this tick, run one sample of an on-board move. `elapsed` is the
 * number of periods since the previous call: 1, or more when the interrupt was held up
 * past whole periods (a port whose timer can tell; others pass 1). The tick number and the
 * watchdog's clock advance by it, so that late samples show as a jump in the tick. */
void dbfw_timer_isr(uint32_t elapsed);

/* Main loop, as often as convenient: work that is not due at a tick (lock-step boards run
 * an on-board move's samples here, at most DBFW_POLL_SAMPLES a call). Returns non-zero
 * while such work is left. */
int dbfw_poll(void);
#define DBFW_POLL_SAMPLES 8u

/* The link is gone (TCP closed, a serial line unplugged): command 0, wait for HELLO. */
void dbfw_link_lost(void);

/* Power-down or the host program's SIGINT: command 0 and stop any move. */
void dbfw_shutdown(void);

/* For ports and tests. */
int dbfw_ready(void);            /* a HELLO was accepted on the present link */
uint32_t dbfw_period_us(void);   /* the sample period in force */
int dbfw_lockstep(void);
int dbfw_armed(void);            /* an on-board move is running */
const int16_t *dbfw_command(void); /* the command held */

/* Forget the counters' history (a power-cycled rig in host tests): the extended counts
 * restart at 0 from the present hardware values. Call inside a critical section. */
void dbfw_counters_restart(void);

/* Events reported through dbfw_hal_event(event, a, b, text). */
#define DBFW_EV_HELLO 1u       /* a: dt_us, b: watchdog_ms | version << 16 */
#define DBFW_EV_DAC_ZERO 2u    /* a: DBFW_WHY_* */
#define DBFW_EV_ERROR 3u       /* a: error code, text: the message */
#define DBFW_EV_BAD_CRC 4u     /* a: type, b: seq */
#define DBFW_EV_ZERO 5u
#define DBFW_EV_FAULT 6u       /* a: DBFW_FAULT_*, b: seq | exchange << 8 (host test builds) */
#define DBFW_EV_ARM 7u         /* a: max_samples */
#define DBFW_EV_MOVE_END 8u    /* a: DBFW_END_*, b: samples */

#define DBFW_WHY_HELLO 1
#define DBFW_WHY_WATCHDOG 2    /* b: the watchdog, ms */
#define DBFW_WHY_SAFE 3
#define DBFW_WHY_BYE 4
#define DBFW_WHY_LINK_LOST 5
#define DBFW_WHY_SHUTDOWN 6
#define DBFW_WHY_MOVE_END 7    /* b: DBFW_END_* */

#if DBFW_FAULTS
/* Host test builds: inject faults counted in EXCHANGE frames of a link from 1 (the
 * emulator's --fault KIND:AT[:COUNT]). Returns 0 when added. */
#define DBFW_FAULT_DROP 1u  /* the frame is lost: not executed, not answered */
#define DBFW_FAULT_CRC 2u   /* executed; the reply's checksum is garbled */
#define DBFW_FAULT_CLOSE 3u /* the link is closed instead of executing the frame */
#define DBFW_MAX_FAULTS 8u
int dbfw_add_fault(uint8_t kind, uint32_t at, uint32_t count);
#endif

#ifdef __cplusplus
}
#endif

#endif /* DBFW_CORE_H */
