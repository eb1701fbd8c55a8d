/* dbfw_core.c: the deadbeat board firmware core (see dbfw_core.h and docs/rig-protocol.md).
 *
 * Portable C99; integers only outside the controller's step; no allocation; every entry
 * point takes a bounded time. The board is one static state (a board has one link).
 */
#include "dbfw_core.h"

#include <string.h>

#include "dbfw_controller.h"
#include "dbfw_hal.h"

/* ---- compile-time checks of the configuration ------------------------------------------ */
typedef char dbfw_check_counters[(DBFW_N_COUNTERS >= 1 && DBFW_N_COUNTERS <= 16) ? 1 : -1];
typedef char dbfw_check_dac[(DBFW_N_DAC >= 1 && DBFW_N_DAC <= 16) ? 1 : -1];
typedef char dbfw_check_bits[(DBFW_COUNTER_BITS >= 4 && DBFW_COUNTER_BITS <= 16) ? 1 : -1];
typedef char dbfw_check_dac_range[(DBFW_DAC_MIN < 0 && DBFW_DAC_MAX > 0 &&
                                   DBFW_DAC_MIN >= -32768 && DBFW_DAC_MAX <= 32767) ? 1 : -1];

#define COUNTER_RANGE ((uint32_t)1u << DBFW_COUNTER_BITS)
#define COUNTER_MASK ((uint16_t)(COUNTER_RANGE - 1u))
#define COUNTER_HALF ((uint32_t)1u << (DBFW_COUNTER_BITS - 1))
/* Default watchdog: this many sample periods, at least DEFAULT_WATCHDOG_MIN_US. */
#define DEFAULT_WATCHDOG_PERIODS 20u
#define DEFAULT_WATCHDOG_MIN_US 100000u
#define HELLO_LEN 11u
/* ARM: flags u8, max_samples u32, tol u16, rate_tol u16, settle u16, target i32 * n,
 * and with flags bit 0 the travel limit low i32 * n, high i32 * n. */
#define ARM_HEAD 11u
#define ARM_LEN (ARM_HEAD + 4u * DBFW_N_COUNTERS)
#define ARM_LEN_TRAVEL (ARM_LEN + 8u * DBFW_N_COUNTERS)
#define ACK_LEN 5u
/* SAMPLE: sample u32, tick u32, status u8, end u8, detail u8, counts u32 * n, command i16 * m */
#define SAMPLE_LEN (11u + 4u * DBFW_N_COUNTERS + 2u * DBFW_N_DAC)
#define SAMPLE_FRAME (SAMPLE_LEN + 7u)

typedef char dbfw_check_arm[(ARM_LEN_TRAVEL <= DBFW_MAX_PAYLOAD) ? 1 : -1];

/* ---- CRC-16/CCITT-FALSE ------------------------------------------------------------------ */
static const uint16_t crc_table[256] = {
    0x0000u, 0x1021u, 0x2042u, 0x3063u, 0x4084u, 0x50A5u, 0x60C6u, 0x70E7u,
    0x8108u, 0x9129u, 0xA14Au, 0xB16Bu, 0xC18Cu, 0xD1ADu, 0xE1CEu, 0xF1EFu,
    0x1231u, 0x0210u, 0x3273u, 0x2252u, 0x52B5u, 0x4294u, 0x72F7u, 0x62D6u,
    0x9339u, 0x8318u, 0xB37Bu, 0xA35Au, 0xD3BDu, 0xC39Cu, 0xF3FFu, 0xE3DEu,
    0x2462u, 0x3443u, 0x0420u, 0x1401u, 0x64E6u, 0x74C7u, 0x44A4u, 0x5485u,
    0xA56Au, 0xB54Bu, 0x8528u, 0x9509u, 0xE5EEu, 0xF5CFu, 0xC5ACu, 0xD58Du,
    0x3653u, 0x2672u, 0x1611u, 0x0630u, 0x76D7u, 0x66F6u, 0x5695u, 0x46B4u,
    0xB75Bu, 0xA77Au, 0x9719u, 0x8738u, 0xF7DFu, 0xE7FEu, 0xD79Du, 0xC7BCu,
    0x48C4u, 0x58E5u, 0x6886u, 0x78A7u, 0x0840u, 0x1861u, 0x2802u, 0x3823u,
    0xC9CCu, 0xD9EDu, 0xE98Eu, 0xF9AFu, 0x8948u, 0x9969u, 0xA90Au, 0xB92Bu,
    0x5AF5u, 0x4AD4u, 0x7AB7u, 0x6A96u, 0x1A71u, 0x0A50u, 0x3A33u, 0x2A12u,
    0xDBFDu, 0xCBDCu, 0xFBBFu, 0xEB9Eu, 0x9B79u, 0x8B58u, 0xBB3Bu, 0xAB1Au,
    0x6CA6u, 0x7C87u, 0x4CE4u, 0x5CC5u, 0x2C22u, 0x3C03u, 0x0C60u, 0x1C41u,
    0xEDAEu, 0xFD8Fu, 0xCDECu, 0xDDCDu, 0xAD2Au, 0xBD0Bu, 0x8D68u, 0x9D49u,
    0x7E97u, 0x6EB6u, 0x5ED5u, 0x4EF4u, 0x3E13u, 0x2E32u, 0x1E51u, 0x0E70u,
    0xFF9Fu, 0xEFBEu, 0xDFDDu, 0xCFFCu, 0xBF1Bu, 0xAF3Au, 0x9F59u, 0x8F78u,
    0x9188u, 0x81A9u, 0xB1CAu, 0xA1EBu, 0xD10Cu, 0xC12Du, 0xF14Eu, 0xE16Fu,
    0x1080u, 0x00A1u, 0x30C2u, 0x20E3u, 0x5004u, 0x4025u, 0x7046u, 0x6067u,
    0x83B9u, 0x9398u, 0xA3FBu, 0xB3DAu, 0xC33Du, 0xD31Cu, 0xE37Fu, 0xF35Eu,
    0x02B1u, 0x1290u, 0x22F3u, 0x32D2u, 0x4235u, 0x5214u, 0x6277u, 0x7256u,
    0xB5EAu, 0xA5CBu, 0x95A8u, 0x8589u, 0xF56Eu, 0xE54Fu, 0xD52Cu, 0xC50Du,
    0x34E2u, 0x24C3u, 0x14A0u, 0x0481u, 0x7466u, 0x6447u, 0x5424u, 0x4405u,
    0xA7DBu, 0xB7FAu, 0x8799u, 0x97B8u, 0xE75Fu, 0xF77Eu, 0xC71Du, 0xD73Cu,
    0x26D3u, 0x36F2u, 0x0691u, 0x16B0u, 0x6657u, 0x7676u, 0x4615u, 0x5634u,
    0xD94Cu, 0xC96Du, 0xF90Eu, 0xE92Fu, 0x99C8u, 0x89E9u, 0xB98Au, 0xA9ABu,
    0x5844u, 0x4865u, 0x7806u, 0x6827u, 0x18C0u, 0x08E1u, 0x3882u, 0x28A3u,
    0xCB7Du, 0xDB5Cu, 0xEB3Fu, 0xFB1Eu, 0x8BF9u, 0x9BD8u, 0xABBBu, 0xBB9Au,
    0x4A75u, 0x5A54u, 0x6A37u, 0x7A16u, 0x0AF1u, 0x1AD0u, 0x2AB3u, 0x3A92u,
    0xFD2Eu, 0xED0Fu, 0xDD6Cu, 0xCD4Du, 0xBDAAu, 0xAD8Bu, 0x9DE8u, 0x8DC9u,
    0x7C26u, 0x6C07u, 0x5C64u, 0x4C45u, 0x3CA2u, 0x2C83u, 0x1CE0u, 0x0CC1u,
    0xEF1Fu, 0xFF3Eu, 0xCF5Du, 0xDF7Cu, 0xAF9Bu, 0xBFBAu, 0x8FD9u, 0x9FF8u,
    0x6E17u, 0x7E36u, 0x4E55u, 0x5E74u, 0x2E93u, 0x3EB2u, 0x0ED1u, 0x1EF0u
};

uint16_t dbfw_crc16(const uint8_t *data, uint16_t n) {
    uint16_t crc = 0xFFFFu;
    while (n--) {
        crc = (uint16_t)((crc << 8) ^ crc_table[((crc >> 8) ^ *data++) & 0xFFu]);
    }
    return crc;
}

uint16_t dbfw_encode_frame(uint8_t type, uint8_t seq, const uint8_t *payload, uint8_t len,
                           uint8_t out[DBFW_MAX_FRAME]) {
    uint16_t crc;
    out[0] = 0xA5u;
    out[1] = 0x5Au;
    out[2] = type;
    out[3] = seq;
    out[4] = len;
    if (len) {
        memcpy(out + 5, payload, len);
    }
    crc = dbfw_crc16(out + 2, (uint16_t)(3u + len));
    out[5 + len] = (uint8_t)(crc >> 8);
    out[6 + len] = (uint8_t)(crc & 0xFFu);
    return (uint16_t)(7u + len);
}

/* ---- the receiver ------------------------------------------------------------------------ */
void dbfw_decoder_init(dbfw_decoder *d) {
    d->len = 0;
    d->rescan = 0;
}

static int is_sync(const dbfw_decoder *d, uint16_t i) {
    return d->buf[i] == 0xA5u && d->buf[i + 1] == 0x5Au;
}

static void drop_front(dbfw_decoder *d, uint16_t n) {
    if (n >= d->len) {
        d->len = 0;
    } else {
        memmove(d->buf, d->buf + n, (size_t)(d->len - n));
        d->len = (uint16_t)(d->len - n);
    }
    d->rescan = 1;
}

/* Whether a complete frame with a valid checksum starts at the sync at j. */
static int valid_frame_at(const dbfw_decoder *d, uint16_t j) {
    uint16_t end, crc;
    if (d->len - j < DBFW_MIN_FRAME) {
        return 0;
    }
    end = (uint16_t)(j + DBFW_MIN_FRAME + d->buf[j + 4]);
    if (end > d->len) {
        return 0;
    }
    crc = dbfw_crc16(d->buf + j + 2, (uint16_t)(end - j - 4));
    return crc == (uint16_t)((d->buf[end - 2] << 8) | d->buf[end - 1]);
}

/* While the header at 0 waits for its bytes: where a later valid frame starts (0: none).
 * After the front moved, every later sync is checked; else only a frame ending at the
 * newest byte can be new. */
static uint16_t later_valid_frame(dbfw_decoder *d) {
    uint16_t j;
    int all = d->rescan;
    d->rescan = 0;
    for (j = 1; j + DBFW_MIN_FRAME <= d->len; ++j) {
        if (!is_sync(d, j)) {
            continue;
        }
        if (!all && (uint16_t)(j + DBFW_MIN_FRAME + d->buf[j + 4]) != d->len) {
            continue;
        }
        if (valid_frame_at(d, j)) {
            return j;
        }
    }
    return 0;
}

void dbfw_decoder_push(dbfw_decoder *d, uint8_t byte, dbfw_frame_fn fn, void *ctx) {
    if (d->len >= DBFW_MAX_FRAME) {
        drop_front(d, 1); /* cannot happen: a frame completes at DBFW_MAX_FRAME bytes */
    }
    d->buf[d->len++] = byte;
    for (;;) {
        uint16_t i = 0, need, later, crc_got, crc_want;
        dbfw_frame f;
        while (i + 1 < d->len && !is_sync(d, i)) {
            ++i;
        }
        if (i + 1 >= d->len) { /* no sync: keep a last A5, which may start one */
            uint16_t keep = (uint16_t)(d->len && d->buf[d->len - 1] == 0xA5u);
            if (d->len - keep) {
                drop_front(d, (uint16_t)(d->len - keep));
            }
            return;
        }
        if (i) {
            drop_front(d, i);
        }
        if (d->len < 5) {
            return;
        }
        need = (uint16_t)(DBFW_MIN_FRAME + d->buf[4]);
        if (d->len < need) {
            later = later_valid_frame(d);
            if (!later) {
                return; /* wait for the rest of this frame */
            }
            drop_front(d, later); /* a false header */
            continue;
        }
        crc_want = dbfw_crc16(d->buf + 2, (uint16_t)(need - 4));
        crc_got = (uint16_t)((d->buf[need - 2] << 8) | d->buf[need - 1]);
        f.type = d->buf[2];
        f.seq = d->buf[3];
        f.len = d->buf[4];
        f.crc_ok = (uint8_t)(crc_got == crc_want);
        f.payload = d->buf + 5;
        fn(ctx, &f);
        /* a good frame is consumed; after a bad one, scanning resumes at the next byte */
        drop_front(d, f.crc_ok ? need : 1u);
    }
}

/* ---- small helpers ---------------------------------------------------------------------- */
typedef struct {
    uint8_t b[DBFW_MAX_PAYLOAD];
    uint8_t n;
} payload_t;

static void put8(payload_t *p, uint8_t v) {
    if (p->n < DBFW_MAX_PAYLOAD) {
        p->b[p->n++] = v;
    }
}
static void put16(payload_t *p, uint16_t v) {
    put8(p, (uint8_t)(v >> 8));
    put8(p, (uint8_t)(v & 0xFFu));
}
static void put32(payload_t *p, uint32_t v) {
    put16(p, (uint16_t)(v >> 16));
    put16(p, (uint16_t)(v & 0xFFFFu));
}
static void put_i16(payload_t *p, int16_t v) {
    put16(p, (uint16_t)(v < 0 ? (uint16_t)(65536L + v) : (uint16_t)v));
}
static uint16_t get16(const uint8_t *b) {
    return (uint16_t)((b[0] << 8) | b[1]);
}
static uint32_t get32(const uint8_t *b) {
    return ((uint32_t)b[0] << 24) | ((uint32_t)b[1] << 16) | ((uint32_t)b[2] << 8) | b[3];
}
static int32_t to_signed32(uint32_t v) {
    return v <= 0x7FFFFFFFul ? (int32_t)v : -(int32_t)(~v) - 1;
}
static int16_t get_i16(const uint8_t *b) {
    uint16_t v = get16(b);
    return v <= 0x7FFFu ? (int16_t)v : (int16_t)(-(int16_t)(uint16_t)~v - 1);
}

/* Messages of ERROR replies, built without printf. */
typedef struct {
    char s[DBFW_MAX_PAYLOAD];
    uint8_t n;
} text_t;

static void text_str(text_t *t, const char *s) {
    while (*s && t->n < DBFW_MAX_PAYLOAD - 2) {
        t->s[t->n++] = *s++;
    }
    t->s[t->n] = '\0';
}
static void text_u32(text_t *t, uint32_t v) {
    char digits[10];
    int k = 0;
    do {
        digits[k++] = (char)('0' + (int)(v % 10u));
        v /= 10u;
    } while (v && k < 10);
    while (k-- > 0 && t->n < DBFW_MAX_PAYLOAD - 2) {
        t->s[t->n++] = digits[k];
    }
    t->s[t->n] = '\0';
}
static void text_i32(text_t *t, int32_t v) {
    if (v < 0) {
        text_str(t, "-");
        text_u32(t, (uint32_t)(-(v + 1)) + 1u);
    } else {
        text_u32(t, (uint32_t)v);
    }
}
/* Microseconds as milliseconds, as Python's '%g' prints them: 100 -> "0.1", 5000 -> "5". */
static void text_ms(text_t *t, uint32_t us) {
    uint32_t frac = us % 1000u;
    char d[4];
    int k;
    text_u32(t, us / 1000u);
    if (!frac) {
        return;
    }
    d[0] = (char)('0' + (int)(frac / 100u));
    d[1] = (char)('0' + (int)(frac / 10u % 10u));
    d[2] = (char)('0' + (int)(frac % 10u));
    k = 3;
    while (k > 0 && d[k - 1] == '0') {
        --k;
    }
    d[k] = '\0';
    text_str(t, ".");
    text_str(t, d);
}
static void text_hex8(text_t *t, uint8_t v) {
    static const char hex[] = "0123456789abcdef";
    char s[3];
    s[0] = hex[v >> 4];
    s[1] = hex[v & 0xFu];
    s[2] = '\0';
    text_str(t, s);
}

/* ---- the board's state ------------------------------------------------------------------ */
typedef struct {
    uint32_t sample;
    uint32_t tick;
    uint8_t status;
    uint8_t end;
    uint8_t detail;
    uint32_t counts[DBFW_N_COUNTERS];
    int16_t command[DBFW_N_DAC];
} sample_record;

#if DBFW_FAULTS
typedef struct {
    uint8_t kind;
    uint32_t at;
    uint32_t count;
} fault_t;
#endif

static struct {
    dbfw_options opt;
    uint8_t ready;
    uint8_t version;
    uint32_t dt_us;
    uint32_t watchdog_us;
    uint32_t silence_us;
    uint32_t tick;
    uint32_t exchanges;
    uint16_t trips;
    uint8_t status;
    uint8_t running;
    int16_t command[DBFW_N_DAC];
    uint16_t last_raw[DBFW_N_COUNTERS];
    uint16_t zero_raw[DBFW_N_COUNTERS];
    uint32_t wide[DBFW_N_COUNTERS];
    /* an EXCHANGE applied, its reply due at the next tick (clocked boards) */
    uint8_t pending;
    uint8_t pending_seq;
    uint8_t pending_garble;
    /* the last reply, for a retry */
    uint8_t cache_valid;
    uint8_t cache_type;
    uint8_t cache_seq;
    uint16_t cache_len;
    uint8_t cache[DBFW_MAX_FRAME];
    uint8_t tx[DBFW_MAX_FRAME]; /* scratch frame (entry points never run concurrently) */
    dbfw_decoder rx;
    /* the on-board move */
    uint8_t armed;
    uint8_t travel;
    uint32_t k;           /* the next sample */
    uint32_t max_samples;
    uint16_t tol;
    uint16_t rate_tol;
    uint16_t settle;
    uint16_t calm;
    int32_t target[DBFW_N_COUNTERS];
    int32_t lo[DBFW_N_COUNTERS];
    int32_t hi[DBFW_N_COUNTERS];
    int32_t prev[DBFW_N_COUNTERS];
    uint32_t produced; /* samples 0 .. produced - 1 exist */
    uint32_t acked;    /* the host has every sample before this one */
    sample_record hist[DBFW_HISTORY];
#if DBFW_FAULTS
    uint32_t link_exchanges;
    uint8_t n_faults;
    fault_t faults[DBFW_MAX_FAULTS];
#endif
} B;

static int any_command(void) {
    uint8_t j;
    for (j = 0; j < DBFW_N_DAC; ++j) {
        if (B.command[j]) {
            return 1;
        }
    }
    return 0;
}

static void command_zero(int32_t why, int32_t detail) {
    memset(B.command, 0, sizeof B.command);
    dbfw_hal_write_dac(B.command);
    dbfw_hal_event(DBFW_EV_DAC_ZERO, why, detail, "");
}

/* Latch the hardware counters and add each one's change, folded into
 * [-2^(bits-1), 2^(bits-1)), to its 32-bit count (modulo 2^32). */
static void extend_counts(void) {
    uint16_t raw[DBFW_N_COUNTERS];
    uint8_t i;
    dbfw_hal_read_counters(raw);
    for (i = 0; i < DBFW_N_COUNTERS; ++i) {
        uint16_t now = (uint16_t)(raw[i] & COUNTER_MASK);
        uint32_t d = (uint32_t)((uint16_t)(now - B.last_raw[i]) & COUNTER_MASK);
        if (d >= COUNTER_HALF) {
            d -= COUNTER_RANGE; /* wraps: the negative change modulo 2^32 */
        }
        B.wide[i] += d;
        B.last_raw[i] = now;
    }
}

void dbfw_counters_restart(void) {
    uint16_t raw[DBFW_N_COUNTERS];
    uint8_t i;
    dbfw_hal_read_counters(raw);
    for (i = 0; i < DBFW_N_COUNTERS; ++i) {
        B.last_raw[i] = (uint16_t)(raw[i] & COUNTER_MASK);
        B.zero_raw[i] = B.last_raw[i];
        B.wide[i] = 0;
    }
}

/* ---- sending ---------------------------------------------------------------------------- */
static void send_tx(uint16_t len, uint8_t garble) {
    if (garble) {
        B.tx[len - 1] ^= 0xFFu;
        dbfw_hal_event(DBFW_EV_FAULT, 2, B.tx[3], "crc");
    }
    (void)dbfw_hal_serial_write(B.tx, len);
}

/* Answer the request (type, seq) and keep the answer for a retry. */
static void reply_to(uint8_t req_type, uint8_t seq, uint8_t rtype, const payload_t *p,
                     uint8_t garble) {
    uint16_t len = dbfw_encode_frame(rtype, seq, p ? p->b : 0, p ? p->n : 0, B.tx);
    memcpy(B.cache, B.tx, len);
    B.cache_len = len;
    B.cache_type = req_type;
    B.cache_seq = seq;
    B.cache_valid = 1;
    send_tx(len, garble);
}

static void reply(const dbfw_frame *req, const payload_t *p) {
    reply_to(req->type, req->seq, (uint8_t)(req->type | DBFW_T_REPLY), p, 0);
}

static void error_reply(const dbfw_frame *req, uint8_t code, const text_t *t) {
    payload_t p;
    uint8_t i;
    p.n = 0;
    put8(&p, code);
    for (i = 0; i < t->n; ++i) {
        put8(&p, (uint8_t)t->s[i]);
    }
    dbfw_hal_event(DBFW_EV_ERROR, code, 0, t->s);
    reply_to(req->type, req->seq, DBFW_T_ERROR, &p, 0);
}

static void error_text(const dbfw_frame *req, uint8_t code, const char *s) {
    text_t t;
    t.n = 0;
    text_str(&t, s);
    error_reply(req, code, &t);
}

static void counts_payload(payload_t *p) {
    uint8_t i;
    p->n = 0;
    put32(p, B.tick);
    put8(p, B.status);
    for (i = 0; i < DBFW_N_COUNTERS; ++i) {
        if (B.version < 2) {
            put16(p, (uint16_t)((uint16_t)(B.last_raw[i] - B.zero_raw[i]) & COUNTER_MASK));
        } else {
            put32(p, B.wide[i]);
        }
    }
}

/* ---- faults (host test builds) ------------------------------------------------------------ */
#if DBFW_FAULTS
int dbfw_add_fault(uint8_t kind, uint32_t at, uint32_t count) {
    if (B.n_faults >= DBFW_MAX_FAULTS || kind < DBFW_FAULT_DROP || kind > DBFW_FAULT_CLOSE ||
        at < 1u || count < 1u) {
        return 1;
    }
    B.faults[B.n_faults].kind = kind;
    B.faults[B.n_faults].at = at;
    B.faults[B.n_faults].count = count;
    ++B.n_faults;
    return 0;
}

static int fault_hits(uint8_t kind, uint32_t n) {
    uint8_t i;
    for (i = 0; i < B.n_faults; ++i) {
        const fault_t *f = &B.faults[i];
        if (f->kind == kind && f->at <= n && n - f->at < f->count) {
            return 1;
        }
    }
    return 0;
}
#endif

/* ---- the on-board move -------------------------------------------------------------------- */
static void send_record(const sample_record *r) {
    payload_t p;
    uint8_t i;
    uint16_t len;
    p.n = 0;
    put32(&p, r->sample);
    put32(&p, r->tick);
    put8(&p, r->status);
    put8(&p, r->end);
    put8(&p, r->detail);
    for (i = 0; i < DBFW_N_COUNTERS; ++i) {
        put32(&p, r->counts[i]);
    }
    for (i = 0; i < DBFW_N_DAC; ++i) {
        put_i16(&p, r->command[i]);
    }
    len = dbfw_encode_frame(DBFW_T_SAMPLE, (uint8_t)(r->sample & 0xFFu), p.b, p.n, B.tx);
    (void)dbfw_hal_serial_write(B.tx, len); /* lost: the host asks again (ACK) */
}

/* Keep and send sample k: the counts latched now, the command it holds from now. */
static void record_sample(uint8_t end, uint8_t detail) {
    sample_record *r = &B.hist[B.k % DBFW_HISTORY];
    uint8_t i;
    r->sample = B.k;
    r->tick = B.tick;
    r->status = B.status;
    r->end = end;
    r->detail = detail;
    for (i = 0; i < DBFW_N_COUNTERS; ++i) {
        r->counts[i] = B.wide[i];
    }
    for (i = 0; i < DBFW_N_DAC; ++i) {
        r->command[i] = B.command[i];
    }
    B.status = 0;
    B.produced = B.k + 1u;
    send_record(r);
}

/* The move ends at sample k (the counts just latched): command 0 and say why. */
static void end_move(uint8_t end, uint8_t detail, int32_t why) {
    if (!B.armed) {
        return;
    }
    B.armed = 0;
    memset(B.command, 0, sizeof B.command);
    dbfw_hal_write_dac(B.command);
    record_sample(end, detail);
    dbfw_hal_event(DBFW_EV_MOVE_END, end, (int32_t)B.k + 1, "");
    if (why) {
        dbfw_hal_event(DBFW_EV_DAC_ZERO, why, end, "");
    }
}

/* One sample of the move, on counts just latched: the same order as the host's loop
 * (travel limit, time up, command, settled). */
static void move_sample(void) {
    int32_t x[DBFW_N_COUNTERS];
    int16_t u[DBFW_N_DAC];
    uint8_t i, settled = 1;
    int rc;
    if (!B.opt.lockstep && B.produced - B.acked >= DBFW_HISTORY) {
        end_move(DBFW_END_BEHIND, 0, DBFW_WHY_MOVE_END);
        return;
    }
    for (i = 0; i < DBFW_N_COUNTERS; ++i) {
        x[i] = to_signed32(B.wide[i]);
        if (B.k == 0) {
            B.prev[i] = x[i];
        }
    }
    if (B.travel) {
        for (i = 0; i < DBFW_N_COUNTERS; ++i) {
            if (x[i] < B.lo[i] || x[i] > B.hi[i]) {
                end_move(DBFW_END_TRAVEL, i, DBFW_WHY_MOVE_END);
                return;
            }
        }
    }
    if (B.k >= B.max_samples) {
        end_move(DBFW_END_DONE, 0, DBFW_WHY_MOVE_END);
        return;
    }
#if DBFW_HAS_CONTROLLER
    rc = dbfw_ctl_step(x, u);
#else
    rc = -1;
    memset(u, 0, sizeof u);
#endif
    if (rc != 0) {
        end_move(DBFW_END_CONTROLLER, (uint8_t)(rc & 0xFF), DBFW_WHY_MOVE_END);
        return;
    }
    for (i = 0; i < DBFW_N_COUNTERS; ++i) {
        /* |x - target| <= tol and |x - x_prev| <= rate_tol, in 64 bits: no overflow */
        int64_t e = (int64_t)x[i] - B.target[i];
        int64_t d = (int64_t)x[i] - B.prev[i];
        if (e < -(int64_t)B.tol || e > (int64_t)B.tol || d < -(int64_t)B.rate_tol ||
            d > (int64_t)B.rate_tol) {
            settled = 0;
        }
        B.prev[i] = x[i];
    }
    B.calm = settled ? (uint16_t)(B.calm < 0xFFFFu ? B.calm + 1u : B.calm) : 0u;
    if (B.settle && B.calm >= B.settle) {
        end_move(DBFW_END_SETTLED, 0, DBFW_WHY_MOVE_END);
        return;
    }
    for (i = 0; i < DBFW_N_DAC; ++i) {
        B.command[i] = u[i];
    }
    dbfw_hal_write_dac(B.command);
    record_sample(DBFW_END_RUNNING, 0);
    ++B.k;
}

/* ---- requests ---------------------------------------------------------------------------- */
static void on_hello(const dbfw_frame *f) {
    const uint8_t *p = f->payload;
    uint8_t version;
    uint32_t dt_us;
    uint16_t wd_ms;
    payload_t r;
    text_t t;
    const char *name = DBFW_NAME;
    uint8_t flags;
    t.n = 0;
    if (f->len != HELLO_LEN) {
        text_str(&t, "HELLO payload must be 11 bytes, got ");
        text_u32(&t, f->len);
        error_reply(f, DBFW_E_FRAME, &t);
        return;
    }
    if (memcmp(p, "DBRG", 4) != 0) {
        error_text(f, DBFW_E_FRAME, "HELLO must start with DBRG");
        return;
    }
    version = p[4];
    dt_us = get32(p + 5);
    wd_ms = get16(p + 9);
    if (version < 1u || version > B.opt.max_version) {
        uint8_t v;
        text_str(&t, "the board speaks protocol version");
        if (B.opt.max_version == 1u) {
            text_str(&t, " 1");
        } else {
            text_str(&t, "s");
            for (v = 1; v <= B.opt.max_version; ++v) {
                text_str(&t, v == 1u ? " " : (v == B.opt.max_version ? " and " : ", "));
                text_u32(&t, v);
            }
        }
        text_str(&t, ", the host asked for ");
        text_u32(&t, version);
        error_reply(f, DBFW_E_VERSION, &t);
        return;
    }
    if (!dt_us) {
        dt_us = DBFW_DT_DEFAULT_US;
    }
    if (dt_us < DBFW_DT_MIN_US || dt_us > DBFW_DT_MAX_US) {
        text_str(&t, "sample period ");
        text_ms(&t, dt_us);
        text_str(&t, " ms is outside the board's ");
        text_ms(&t, DBFW_DT_MIN_US);
        text_str(&t, "..");
        text_ms(&t, DBFW_DT_MAX_US);
        text_str(&t, " ms");
        error_reply(f, DBFW_E_SAMPLE_TIME, &t);
        return;
    }
    if (dbfw_hal_timer_start(dt_us) != 0) {
        text_str(&t, "the board's timer cannot keep a period of ");
        text_ms(&t, dt_us);
        text_str(&t, " ms");
        error_reply(f, DBFW_E_SAMPLE_TIME, &t);
        return;
    }
    if (B.armed) {
        extend_counts();
        end_move(DBFW_END_SAFE, 0, 0);
    }
    command_zero(DBFW_WHY_HELLO, 0);
    B.ready = 1;
    B.version = version;
    B.dt_us = dt_us;
    if (wd_ms) {
        B.watchdog_us = (uint32_t)wd_ms * 1000u;
    } else {
        B.watchdog_us = DEFAULT_WATCHDOG_PERIODS * dt_us;
        if (B.watchdog_us < DEFAULT_WATCHDOG_MIN_US) {
            B.watchdog_us = DEFAULT_WATCHDOG_MIN_US;
        }
    }
    B.silence_us = 0;
    B.tick = 0;
    B.status = 0;
    B.running = 0;
    B.pending = 0;
    B.cache_valid = 0;
    B.produced = B.acked = B.k = 0;
    dbfw_hal_event(DBFW_EV_HELLO, (int32_t)dt_us,
                   (int32_t)((B.watchdog_us / 1000u) | ((uint32_t)version << 16)), "");
    flags = B.opt.lockstep ? DBFW_F_LOCKSTEP : DBFW_F_CLOCKED;
    if (version >= 3u && DBFW_HAS_CONTROLLER) {
        flags |= DBFW_F_ON_BOARD;
    }
    r.n = 0;
    put8(&r, version);
    put8(&r, DBFW_N_DAC);
    put8(&r, DBFW_N_COUNTERS);
    put8(&r, DBFW_COUNTER_BITS);
    put32(&r, DBFW_COUNTS_PER_REV);
    put_i16(&r, DBFW_DAC_MIN);
    put_i16(&r, DBFW_DAC_MAX);
    put32(&r, dt_us);
    put32(&r, DBFW_DT_MIN_US);
    put32(&r, DBFW_DT_MAX_US);
    put8(&r, flags);
    put32(&r, DBFW_VOLTS_PER_COUNT_UV);
    if (version >= 2u) {
        uint32_t ms = B.watchdog_us / 1000u;
        put16(&r, (uint16_t)(ms > 0xFFFFu ? 0xFFFFu : ms));
    }
    if (version >= 3u) {
        put32(&r, (uint32_t)(DBFW_CONTROLLER_HASH >> 32));
        put32(&r, (uint32_t)(DBFW_CONTROLLER_HASH & 0xFFFFFFFFu));
    }
    while (*name) {
        put8(&r, (uint8_t)*name++);
    }
    reply(f, &r);
}

static void on_exchange(const dbfw_frame *f) {
    int16_t values[DBFW_N_DAC];
    uint8_t j, garble = 0;
    text_t t;
    payload_t p;
    t.n = 0;
    if (B.armed) {
        error_text(f, DBFW_E_ON_BOARD, "an on-board move is running (SAFE stops it)");
        return;
    }
    if (f->len % 2u) {
        text_str(&t, "an EXCHANGE payload holds i16 values, got ");
        text_u32(&t, f->len);
        text_str(&t, " bytes");
        error_reply(f, DBFW_E_FRAME, &t);
        return;
    }
    if (f->len != 2u * DBFW_N_DAC) {
        text_str(&t, "EXCHANGE needs ");
        text_u32(&t, DBFW_N_DAC);
        text_str(&t, DBFW_N_DAC == 1 ? " command, got " : " commands, got ");
        text_u32(&t, f->len / 2u);
        error_reply(f, DBFW_E_FRAME, &t);
        return;
    }
    for (j = 0; j < DBFW_N_DAC; ++j) {
        values[j] = get_i16(f->payload + 2u * j);
        if (values[j] < DBFW_DAC_MIN || values[j] > DBFW_DAC_MAX) {
            text_str(&t, "command ");
            text_i32(&t, values[j]);
            text_str(&t, " outside ");
            text_i32(&t, DBFW_DAC_MIN);
            text_str(&t, "..");
            text_i32(&t, DBFW_DAC_MAX);
            error_reply(f, DBFW_E_COMMAND, &t);
            return;
        }
    }
    ++B.exchanges;
#if DBFW_FAULTS
    garble = (uint8_t)fault_hits(DBFW_FAULT_CRC, B.link_exchanges);
#endif
    B.running = 1;
    for (j = 0; j < DBFW_N_DAC; ++j) {
        B.command[j] = values[j];
    }
    dbfw_hal_write_dac(B.command);
#if DBFW_LOCKSTEP
    if (B.opt.lockstep) {
        dbfw_hal_lockstep_advance();
        ++B.tick;
        extend_counts();
        counts_payload(&p);
        B.status = 0;
        reply_to(f->type, f->seq, (uint8_t)(f->type | DBFW_T_REPLY), &p, garble);
        return;
    }
#endif
    (void)p;
    B.pending = 1;
    B.pending_seq = f->seq;
    B.pending_garble = garble;
}

static void on_arm(const dbfw_frame *f) {
    const uint8_t *p = f->payload;
    uint8_t i, flags;
    text_t t;
    payload_t r;
    t.n = 0;
    if (!DBFW_HAS_CONTROLLER) {
        error_text(f, DBFW_E_ON_BOARD, "this board has no on-board controller");
        return;
    }
    if (B.armed) {
        error_text(f, DBFW_E_ON_BOARD, "an on-board move is already running");
        return;
    }
    flags = f->len ? p[0] : 0u;
    if (f->len != ((flags & 1u) ? ARM_LEN_TRAVEL : ARM_LEN)) {
        text_str(&t, "ARM payload must be ");
        text_u32(&t, (flags & 1u) ? ARM_LEN_TRAVEL : ARM_LEN);
        text_str(&t, " bytes for ");
        text_u32(&t, DBFW_N_COUNTERS);
        text_str(&t, " counters, got ");
        text_u32(&t, f->len);
        error_reply(f, DBFW_E_FRAME, &t);
        return;
    }
    if (B.dt_us != DBFW_DT_DEFAULT_US) {
        text_str(&t, "the on-board controller was designed for a sample period of ");
        text_ms(&t, DBFW_DT_DEFAULT_US);
        text_str(&t, " ms; the board runs at ");
        text_ms(&t, B.dt_us);
        text_str(&t, " ms");
        error_reply(f, DBFW_E_SAMPLE_TIME, &t);
        return;
    }
    B.travel = (uint8_t)(flags & 1u);
    B.max_samples = get32(p + 1);
    B.tol = get16(p + 5);
    B.rate_tol = get16(p + 7);
    B.settle = get16(p + 9);
    for (i = 0; i < DBFW_N_COUNTERS; ++i) {
        B.target[i] = to_signed32(get32(p + ARM_HEAD + 4u * i));
        if (B.travel) {
            B.lo[i] = to_signed32(get32(p + ARM_LEN + 4u * i));
            B.hi[i] = to_signed32(get32(p + ARM_LEN + 4u * (DBFW_N_COUNTERS + i)));
        }
    }
    B.running = 0;
    B.pending = 0;
    B.k = 0;
    B.calm = 0;
    B.produced = 0;
    B.acked = 0;
    B.status = 0;
#if DBFW_HAS_CONTROLLER
    dbfw_ctl_begin(B.target);
#endif
    B.armed = 1;
    dbfw_hal_event(DBFW_EV_ARM, (int32_t)B.max_samples, 0, "");
    r.n = 0;
    put32(&r, B.tick);
    reply(f, &r);
}

static void on_ack(const dbfw_frame *f) {
    uint32_t next, s;
    if (f->len != ACK_LEN) {
        error_text(f, DBFW_E_FRAME, "ACK payload must be 5 bytes");
        return;
    }
    next = get32(f->payload);
    if (next > B.acked && next <= B.produced) {
        B.acked = next;
    }
    if (!(f->payload[4] & 1u)) {
        return;
    }
    /* send again what is still kept, from next on */
    for (s = next; s < B.produced; ++s) {
        if (B.produced - s > DBFW_HISTORY) {
            continue; /* fell out of the history: the host will say so */
        }
        if (dbfw_hal_serial_room() < SAMPLE_FRAME) {
            break;
        }
        send_record(&B.hist[s % DBFW_HISTORY]);
    }
}

static void on_frame(void *ctx, const dbfw_frame *f) {
    payload_t p;
    text_t t;
    (void)ctx;
    if (!f->crc_ok) {
        dbfw_hal_event(DBFW_EV_BAD_CRC, f->type, f->seq, "");
        return;
    }
    if (f->type == DBFW_T_HELLO) {
        on_hello(f);
        return;
    }
    if (!B.ready) {
        error_text(f, DBFW_E_NOT_READY, "send HELLO first");
        return;
    }
    B.silence_us = 0;
    if (f->type == DBFW_T_EXCHANGE) {
#if DBFW_FAULTS
        ++B.link_exchanges;
        if (fault_hits(DBFW_FAULT_DROP, B.link_exchanges)) {
            dbfw_hal_event(DBFW_EV_FAULT, DBFW_FAULT_DROP,
                           (int32_t)(f->seq | (B.link_exchanges << 8)), "drop");
            return;
        }
        if (fault_hits(DBFW_FAULT_CLOSE, B.link_exchanges)) {
            dbfw_hal_event(DBFW_EV_FAULT, DBFW_FAULT_CLOSE,
                           (int32_t)(f->seq | (B.link_exchanges << 8)), "close");
            dbfw_hal_serial_close();
            return;
        }
#endif
    }
    if (f->type == DBFW_T_ACK && B.version >= 3u) {
        on_ack(f); /* not answered, not cached */
        return;
    }
    /* a retry of the last request: answer again, do not execute again */
    if (B.cache_valid && B.cache_type == f->type && B.cache_seq == f->seq) {
        memcpy(B.tx, B.cache, B.cache_len);
#if DBFW_FAULTS
        send_tx(B.cache_len, (uint8_t)(f->type == DBFW_T_EXCHANGE &&
                                       fault_hits(DBFW_FAULT_CRC, B.link_exchanges)));
#else
        send_tx(B.cache_len, 0);
#endif
        return;
    }
    if (B.pending && f->type == DBFW_T_EXCHANGE && f->seq == B.pending_seq) {
        return; /* already applied; the reply goes out at the tick */
    }
    switch (f->type) {
    case DBFW_T_EXCHANGE:
        on_exchange(f);
        return;
    case DBFW_T_READ:
        extend_counts();
        counts_payload(&p);
        reply(f, &p);
        return;
    case DBFW_T_ZERO:
        if (B.armed) {
            error_text(f, DBFW_E_ON_BOARD, "an on-board move is running (SAFE stops it)");
            return;
        }
        extend_counts();
        dbfw_counters_restart();
        dbfw_hal_event(DBFW_EV_ZERO, 0, 0, "");
        reply(f, 0);
        return;
    case DBFW_T_SAFE:
        B.running = 0;
        B.pending = 0;
        B.status |= DBFW_S_SAFE;
        if (B.armed) {
            extend_counts();
            end_move(DBFW_END_SAFE, 0, 0);
        }
        command_zero(DBFW_WHY_SAFE, 0);
        reply(f, 0);
        return;
    case DBFW_T_STATUS: {
        uint8_t j;
        p.n = 0;
        put32(&p, B.tick);
        put32(&p, B.exchanges);
        put16(&p, B.trips);
        put8(&p, B.status);
        for (j = 0; j < DBFW_N_DAC; ++j) {
            put_i16(&p, B.command[j]);
        }
        reply(f, &p);
        return;
    }
    case DBFW_T_BYE:
        if (B.armed) {
            extend_counts();
            end_move(DBFW_END_SAFE, 0, 0);
        }
        command_zero(DBFW_WHY_BYE, 0);
        reply(f, 0);
        dbfw_hal_serial_close();
        return;
    case DBFW_T_ARM:
        if (B.version >= 3u) {
            on_arm(f);
            return;
        }
        break;
    default:
        break;
    }
    t.n = 0;
    text_str(&t, "unknown frame type 0x");
    text_hex8(&t, f->type);
    error_reply(f, DBFW_E_FRAME, &t);
}

/* ---- entry points ------------------------------------------------------------------------- */
void dbfw_init(const dbfw_options *options) {
    memset(&B, 0, sizeof B);
    if (options) {
        B.opt = *options;
    }
    if (B.opt.max_version < 1u || B.opt.max_version > DBFW_PROTOCOL_MAX) {
        B.opt.max_version = DBFW_PROTOCOL_MAX;
    }
#if !DBFW_LOCKSTEP
    B.opt.lockstep = 0;
#endif
    B.dt_us = DBFW_DT_DEFAULT_US;
    B.watchdog_us = DEFAULT_WATCHDOG_MIN_US;
    dbfw_decoder_init(&B.rx);
    dbfw_counters_restart();
    dbfw_hal_write_dac(B.command);
}

void dbfw_serial_rx(const uint8_t *data, uint16_t n) {
    uint16_t i;
    for (i = 0; i < n; ++i) {
        /* the decoder's own state is the main loop's; a frame is executed atomically */
        dbfw_hal_enter_critical();
        dbfw_decoder_push(&B.rx, data[i], on_frame, 0);
        dbfw_hal_exit_critical();
    }
}

void dbfw_timer_isr(uint32_t elapsed) {
    if (!B.ready) {
        return;
    }
    if (elapsed < 1u) {
        elapsed = 1u;
    }
    if (elapsed > (0xFFFFFFFFul - B.silence_us) / B.dt_us) {
        B.silence_us = 0xFFFFFFFFul; /* silent for longer than any watchdog */
    } else {
        B.silence_us += elapsed * B.dt_us;
    }
    if (!B.opt.lockstep) {
        B.tick += elapsed;
        extend_counts();
        if (elapsed > 1u && B.running) {
            B.status |= DBFW_S_LATE; /* ticks passed without this interrupt */
        }
    }
    if (B.silence_us > B.watchdog_us && (any_command() || B.armed)) {
        /* the host is silent: command 0 (and end a move) */
        ++B.trips;
        B.status |= DBFW_S_WATCHDOG | DBFW_S_SAFE;
        B.running = 0;
        if (B.armed) {
            if (B.opt.lockstep) {
                extend_counts();
            }
            end_move(DBFW_END_WATCHDOG, 0, 0);
        }
        command_zero(DBFW_WHY_WATCHDOG, (int32_t)(B.watchdog_us / 1000u));
    }
    if (B.opt.lockstep) {
        return;
    }
    if (B.armed) {
        move_sample();
    } else if (B.pending) {
        payload_t p;
        counts_payload(&p);
        B.status = 0;
        B.pending = 0;
        reply_to(DBFW_T_EXCHANGE, B.pending_seq, DBFW_T_EXCHANGE | DBFW_T_REPLY, &p,
                 B.pending_garble);
    } else if (B.running) {
        B.status |= DBFW_S_LATE;
    }
}

int dbfw_poll(void) {
    int more = 0;
#if DBFW_LOCKSTEP
    uint8_t n = 0;
    dbfw_hal_enter_critical();
    while (B.ready && B.opt.lockstep && B.armed && n < DBFW_POLL_SAMPLES) {
        if (B.produced - B.acked >= DBFW_HISTORY || dbfw_hal_serial_room() < SAMPLE_FRAME) {
            break; /* wait for the host */
        }
        if (B.k > 0) { /* sample 0 is the counts at arming; every later one a sample on */
            dbfw_hal_lockstep_advance();
            ++B.tick;
        }
        extend_counts();
        move_sample();
        ++n;
    }
    more = B.ready && B.opt.lockstep && B.armed && B.produced - B.acked < DBFW_HISTORY;
    dbfw_hal_exit_critical();
#endif
    return more;
}

void dbfw_link_lost(void) {
    dbfw_hal_enter_critical();
    if (B.ready) {
        B.armed = 0;
        command_zero(DBFW_WHY_LINK_LOST, 0);
    }
    B.ready = 0;
    B.running = 0;
    B.pending = 0;
    B.cache_valid = 0;
#if DBFW_FAULTS
    B.link_exchanges = 0;
#endif
    dbfw_decoder_init(&B.rx);
    dbfw_hal_exit_critical();
}

void dbfw_shutdown(void) {
    dbfw_hal_enter_critical();
    B.armed = 0;
    B.ready = 0;
    B.running = 0;
    B.pending = 0;
    command_zero(DBFW_WHY_SHUTDOWN, 0);
    dbfw_hal_exit_critical();
}

int dbfw_ready(void) {
    return B.ready;
}

uint32_t dbfw_period_us(void) {
    return B.dt_us;
}

int dbfw_lockstep(void) {
    return B.opt.lockstep;
}

int dbfw_armed(void) {
    return B.armed;
}

const int16_t *dbfw_command(void) {
    return B.command;
}
