/* port_posix.c: the POSIX host port of the deadbeat board firmware (the worked example of
 * dbfw_hal.h) and the board-host program.
 *
 *   board-host --listen 127.0.0.1:PORT [--lockstep] [--reset-on-connect] [--protocol N]
 *              [--fault KIND:AT[:COUNT]]... [--events FILE] [--timing FILE]
 *              [--origin C1,C2,...] [--start C1,C2,...] [--spin-us US] [--allow-remote]
 *
 * The serial link is a loopback TCP socket; the timer is a thread that sleeps with
 * clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME) on an absolute schedule (to 150 us
 * before each tick, polling the clock for the rest: --spin-us) and runs
 * dbfw_timer_isr() as the interrupt; the hardware is the exported plant step (host_plant.c)
 * behind the 12-bit counters and the DAC. A mutex stands for masking the timer interrupt.
 * Like the Python emulator, it serves several TCP connections of which one holds the board
 * (the first whose HELLO is accepted); the others may only say HELLO and are answered
 * ERROR 6 (busy) while the holder is active. SIGINT and SIGTERM end it with the DAC at 0.
 *
 * Build: cc -std=c99 -Wall -Wextra -Werror -pedantic -D_POSIX_C_SOURCE=200809L
 *        -DDBFW_LOCKSTEP=1 -DDBFW_FAULTS=1 (see board.mk), link with -lpthread -lm.
 */
#include <errno.h>
#include <fcntl.h>
#include <netdb.h>
#include <netinet/in.h>
#include <netinet/tcp.h>
#include <poll.h>
#include <pthread.h>
#include <sched.h>
#include <signal.h>
#include <stdarg.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/socket.h>
#include <sys/types.h>
#include <time.h>
#include <unistd.h>

#include "dbfw_core.h"
#include "dbfw_hal.h"
#include "host_plant.h"

/* A connection must say HELLO within this long, s; one that holds the board and has sent
 * nothing for IDLE_TIMEOUT loses it to a host that asks (the emulator's rules). */
#define HELLO_TIMEOUT_NS 2000000000LL
#define IDLE_TIMEOUT_NS 1000000000LL
#define MAX_CONNECTIONS 8
/* Bytes queued for the link; a host that reads nothing for this long is not keeping up. */
#define TX_SIZE 65536u
/* Ticks whose timing --timing keeps (the last ones). */
#define TIMING_MAX 400000u
/* A clocked board's timer sleeps until this long before each tick and polls the clock for
 * the rest (--spin-us): a wake-up from clock_nanosleep on a loaded machine is late by tens
 * to hundreds of us, the poll by a few (benchmarks/board.py measures both). */
#define DEFAULT_SPIN_NS 150000LL
/* The main loop wakes at least this often, ns (housekeeping). */
#define MAIN_WAKE_NS 20000000LL

typedef struct {
    int fd; /* -1: a free slot (slots never move: a frame callback may drop another) */
    char peer[64];
    int64_t connected;
    int64_t last_heard;
    int said_hello;
    dbfw_decoder dec;
} conn_t;

static struct {
    /* options */
    int lockstep, reset_on_connect;
    uint8_t protocol;
    FILE *events;
    const char *timing_path;
    /* sockets */
    int listen_fd;
    conn_t conns[MAX_CONNECTIONS];
    int n_conns; /* slots in use */
    int link;   /* the connection bound to the core, or -1 */
    int holder; /* the connection whose HELLO the core accepted, or -1 */
    int close_link;
    char close_why[96];
    int wake[2]; /* self-pipe: signals */
    /* the core's world, under core_mx */
    pthread_mutex_t core_mx;
    int16_t dac[DBFW_N_DAC];
    uint8_t tx[TX_SIZE];
    uint32_t tx_head, tx_len;
    unsigned tx_gen; /* bumped whenever the queue is emptied for another link */
    int link_broken;
    int plant_diverged;
    /* the timer */
    pthread_t timer;
    pthread_mutex_t timer_mx;
    pthread_cond_t timer_cv;
    int64_t period_ns;
    unsigned generation;
    int timer_started, timer_stop;
    int rt; /* SCHED_FIFO granted */
    int64_t spin_ns; /* --spin-us */
    /* timing records */
    int64_t *t_wake, *t_isr;
    uint8_t *t_armed;
    uint32_t n_timing;
    uint64_t ticks, missed;
    int64_t t0;
} H;

static volatile sig_atomic_t stop_requested = 0;

static int64_t now_ns(void) {
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return (int64_t)ts.tv_sec * 1000000000LL + ts.tv_nsec;
}

/* ---- events: one JSON line each, as the emulator's --events -------------------------- */
static void json_text(FILE *f, const char *s) {
    fputc('"', f);
    for (; *s; ++s) {
        unsigned char c = (unsigned char)*s;
        if (c == '"' || c == '\\') {
            fputc('\\', f);
            fputc(c, f);
        } else if (c < 0x20) {
            fprintf(f, "\\u%04x", c);
        } else {
            fputc(c, f);
        }
    }
    fputc('"', f);
}

/* event(name, then "key", "s"|"i"|"d", value ..., NULL): "i" takes a long, "d" a double */
static void event(const char *name, ...) {
    va_list ap;
    const char *key;
    if (!H.events) {
        return;
    }
    fprintf(H.events, "{\"t\": %.6f, \"event\": ", (double)(now_ns() - H.t0) * 1e-9);
    json_text(H.events, name);
    va_start(ap, name);
    while ((key = va_arg(ap, const char *)) != NULL) {
        const char *kind = va_arg(ap, const char *);
        fprintf(H.events, ", ");
        json_text(H.events, key);
        fprintf(H.events, ": ");
        if (kind[0] == 's') {
            json_text(H.events, va_arg(ap, const char *));
        } else if (kind[0] == 'i') {
            fprintf(H.events, "%ld", va_arg(ap, long));
        } else {
            fprintf(H.events, "%.15g", va_arg(ap, double));
        }
    }
    va_end(ap);
    fprintf(H.events, "}\n");
    fflush(H.events);
}

static const char *error_name(int32_t code) {
    static const char *names[] = {"?", "version", "frame", "command", "not-ready",
                                  "sample-time", "busy", "on-board"};
    return code >= 1 && code <= 7 ? names[code] : "?";
}

static const char *end_name(int32_t end) {
    static const char *names[] = {"running", "settled", "done", "travel-limit", "watchdog",
                                  "host SAFE", "controller", "host behind"};
    return end >= 0 && end <= 7 ? names[end] : "?";
}

static const char *type_name(int32_t t) {
    static const char *names[] = {"?", "HELLO", "EXCHANGE", "READ", "ZERO", "SAFE",
                                  "STATUS", "BYE", "ARM", "ACK"};
    return t >= 1 && t <= 9 ? names[t] : "?";
}

void dbfw_hal_event(uint8_t ev, int32_t a, int32_t b, const char *text) {
    char why[96];
    switch (ev) {
    case DBFW_EV_HELLO:
        event("hello", "dt", "d", a * 1e-6, "watchdog", "d", (b & 0xFFFF) * 1e-3, "version",
              "i", (long)(b >> 16), "mode", "s", H.lockstep ? "lockstep" : "wall-clock",
              (char *)NULL);
        break;
    case DBFW_EV_DAC_ZERO:
        switch (a) {
        case DBFW_WHY_HELLO: snprintf(why, sizeof why, "hello"); break;
        case DBFW_WHY_WATCHDOG:
            snprintf(why, sizeof why, "watchdog: host silent for more than %g s", b * 1e-3);
            break;
        case DBFW_WHY_SAFE: snprintf(why, sizeof why, "host SAFE"); break;
        case DBFW_WHY_BYE: snprintf(why, sizeof why, "host BYE"); break;
        case DBFW_WHY_LINK_LOST: snprintf(why, sizeof why, "connection closed"); break;
        case DBFW_WHY_SHUTDOWN: snprintf(why, sizeof why, "board stopped"); break;
        case DBFW_WHY_MOVE_END:
            snprintf(why, sizeof why, "on-board move ended: %s", end_name(b));
            break;
        default: snprintf(why, sizeof why, "?"); break;
        }
        event("dac-zero", "reason", "s", why, (char *)NULL);
        break;
    case DBFW_EV_ERROR:
        event("error", "code", "s", error_name(a), "message", "s", text, (char *)NULL);
        break;
    case DBFW_EV_BAD_CRC:
        event("bad-crc-request", "type", "s", type_name(a), "seq", "i", (long)b, (char *)NULL);
        break;
    case DBFW_EV_ZERO:
        event("zero", (char *)NULL);
        break;
    case DBFW_EV_FAULT:
        if (a == DBFW_FAULT_CRC) {
            event("fault", "kind", "s", "crc", "seq", "i", (long)b, (char *)NULL);
        } else {
            event("fault", "kind", "s", text, "seq", "i", (long)(b & 0xFF), "exchange", "i",
                  (long)(b >> 8), (char *)NULL);
            if (a == DBFW_FAULT_CLOSE) {
                snprintf(H.close_why, sizeof H.close_why, "fault injection: closed mid-move");
            }
        }
        break;
    case DBFW_EV_ARM:
        event("arm", "max_samples", "i", (long)a, (char *)NULL);
        break;
    case DBFW_EV_MOVE_END:
        event("move-end", "end", "s", end_name(a), "samples", "i", (long)b, (char *)NULL);
        break;
    default:
        break;
    }
}

/* ---- the hardware ---------------------------------------------------------------------- */
void dbfw_hal_read_counters(uint16_t raw[DBFW_N_COUNTERS]) {
    if (host_plant_counters(raw) && !H.plant_diverged) {
        H.plant_diverged = 1;
        event("plant", "why", "s", "a position is not finite or beyond 2^50 counts: the "
              "plant diverged; the counters read clamped values", (char *)NULL);
    }
}

void dbfw_hal_write_dac(const int16_t dac[DBFW_N_DAC]) {
    memcpy(H.dac, dac, sizeof H.dac);
}

static void plant_sample(void) {
    int rc = host_plant_step(H.dac);
    if (rc != 0 && !H.plant_diverged) {
        H.plant_diverged = 1;
        event("plant", "why", "s", "the plant step failed", (char *)NULL);
    }
}

void dbfw_hal_lockstep_advance(void) {
    plant_sample();
}

/* ---- the serial link: a TX queue the main thread sends to the link's socket ------------
 * The core queues frames (from the interrupt too) under core_mx; only the main thread
 * sends, outside the lock, so that the timer interrupt never waits for a system call. */
static void flush_tx(void) {
    for (;;) {
        uint8_t chunk[4096];
        uint32_t n, gen;
        int fd, err;
        ssize_t sent;
        pthread_mutex_lock(&H.core_mx);
        n = H.tx_len;
        if (n > TX_SIZE - H.tx_head) {
            n = TX_SIZE - H.tx_head;
        }
        if (n > sizeof chunk) {
            n = sizeof chunk;
        }
        fd = H.link >= 0 && !H.link_broken ? H.conns[H.link].fd : -1;
        gen = H.tx_gen;
        if (n && fd >= 0) {
            memcpy(chunk, H.tx + H.tx_head, n);
        }
        pthread_mutex_unlock(&H.core_mx);
        if (!n || fd < 0) {
            return;
        }
        sent = send(fd, chunk, n, MSG_NOSIGNAL);
        err = errno;
        if (sent < 0 && err == EINTR) {
            continue;
        }
        pthread_mutex_lock(&H.core_mx);
        if (gen == H.tx_gen) { /* the queue was not emptied for another link meanwhile */
            if (sent > 0) {
                H.tx_head = (H.tx_head + (uint32_t)sent) % TX_SIZE;
                H.tx_len -= (uint32_t)sent;
            } else if (err != EAGAIN && err != EWOULDBLOCK) {
                H.link_broken = 1;
            }
        }
        pthread_mutex_unlock(&H.core_mx);
        if (sent < (ssize_t)n) {
            return; /* the socket is full: POLLOUT says when to go on */
        }
    }
}

int dbfw_hal_serial_write(const uint8_t *data, uint16_t n) {
    uint32_t i, tail;
    if (H.link < 0 || TX_SIZE - H.tx_len < n) {
        return 1;
    }
    tail = (H.tx_head + H.tx_len) % TX_SIZE;
    for (i = 0; i < n; ++i) {
        H.tx[(tail + i) % TX_SIZE] = data[i];
    }
    H.tx_len += n;
    return 0;
}

uint16_t dbfw_hal_serial_room(void) {
    uint32_t room = TX_SIZE - H.tx_len;
    return (uint16_t)(room > 0xFFFFu ? 0xFFFFu : room);
}

void dbfw_hal_serial_close(void) {
    H.close_link = 1;
    if (!H.close_why[0]) {
        snprintf(H.close_why, sizeof H.close_why, "host said BYE");
    }
}

void dbfw_hal_enter_critical(void) {
    pthread_mutex_lock(&H.core_mx);
}

void dbfw_hal_exit_critical(void) {
    pthread_mutex_unlock(&H.core_mx);
}

/* ---- the timer: a thread on an absolute clock_nanosleep schedule ------------------------ */
int dbfw_hal_timer_start(uint32_t period_us) {
    pthread_mutex_lock(&H.timer_mx);
    H.period_ns = (int64_t)period_us * 1000;
    ++H.generation;
    H.timer_started = 1;
    pthread_cond_signal(&H.timer_cv);
    pthread_mutex_unlock(&H.timer_mx);
    pthread_kill(H.timer, SIGUSR1); /* cut a sleep on the old schedule short */
    return 0;
}

static void on_usr1(int sig) {
    (void)sig;
}

static struct timespec to_timespec(int64_t ns) {
    struct timespec ts;
    ts.tv_sec = (time_t)(ns / 1000000000LL);
    ts.tv_nsec = (long)(ns % 1000000000LL);
    return ts;
}

/* The timer interrupt after `due` periods (core_mx held): the hardware moved that many
 * periods under the command held, then the interrupt runs once. */
static void tick_once(int64_t woke, int64_t due) {
    int64_t isr0, isr1, k;
    int armed;
    if (!H.lockstep) {
        for (k = 0; k < due; ++k) {
            plant_sample();
        }
    }
    isr0 = now_ns();
    dbfw_timer_isr((uint32_t)due);
    isr1 = now_ns();
    armed = dbfw_armed();
    if (H.t_wake) {
        uint32_t i = (uint32_t)(H.ticks % TIMING_MAX);
        H.t_wake[i] = woke;
        H.t_isr[i] = isr1 - isr0;
        H.t_armed[i] = (uint8_t)armed;
        if (H.n_timing < TIMING_MAX) {
            ++H.n_timing;
        }
    }
    ++H.ticks;
}

static void *timer_main(void *arg) {
    unsigned seen = 0;
    int64_t next = 0, period = 0;
    (void)arg;
    for (;;) {
        struct timespec ts;
        int64_t wake, due, spin;
        int rc;
        pthread_mutex_lock(&H.timer_mx);
        while (!H.timer_started && !H.timer_stop) {
            pthread_cond_wait(&H.timer_cv, &H.timer_mx);
        }
        if (H.timer_stop) {
            pthread_mutex_unlock(&H.timer_mx);
            return NULL;
        }
        if (H.generation != seen) { /* a new period: the schedule starts one period from now */
            seen = H.generation;
            period = H.period_ns;
            next = now_ns() + period;
        }
        pthread_mutex_unlock(&H.timer_mx);
        spin = H.lockstep ? 0 : H.spin_ns; /* a lock-step board's timer is its watchdog's */
        ts = to_timespec(next - spin);
        rc = clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME, &ts, NULL);
        if (rc == EINTR) {
            continue; /* a new period, or the end */
        }
        while (spin && now_ns() < next) {
            /* --spin-us: the last stretch polled (a wake-up from sleep is late by tens of us) */
        }
        pthread_mutex_lock(&H.timer_mx);
        rc = H.timer_stop || H.generation != seen;
        pthread_mutex_unlock(&H.timer_mx);
        if (rc) {
            continue;
        }
        pthread_mutex_lock(&H.core_mx);
        wake = now_ns();
        /* periods due: 1, or more when the thread was held up (the core busy, the machine
         * loaded) as a timer interrupt held up past whole periods: the hardware moved all of
         * them under the held command, the interrupt runs once and is told how many */
        due = 1 + (wake > next ? (wake - next) / period : 0);
        H.missed += (uint64_t)(due - 1);
        tick_once(wake, due);
        next += due * period;
        rc = H.tx_len > 0;
        pthread_mutex_unlock(&H.core_mx);
        if (rc && write(H.wake[1], "t", 1) < 0) {
            /* the pipe is full: the main loop is awake anyway */
        }
    }
}

/* ---- connections ----------------------------------------------------------------------- */
static void drop_conn(int i, const char *why) {
    conn_t *c = &H.conns[i];
    event("disconnect", "peer", "s", c->peer, "why", "s", why, (char *)NULL);
    if (i == H.link) {
        pthread_mutex_lock(&H.core_mx);
        H.tx_len = H.tx_head = 0;
        ++H.tx_gen;
        H.link = -1;
        H.link_broken = 0;
        pthread_mutex_unlock(&H.core_mx);
        dbfw_link_lost(); /* the holder's connection: command 0 */
    }
    if (i == H.holder) {
        H.holder = -1;
    }
    close(c->fd);
    c->fd = -1;
    --H.n_conns;
}

static void accept_conn(void) {
    struct sockaddr_storage addr;
    socklen_t len = sizeof addr;
    char host[48] = "?", serv[16] = "?";
    int one = 1, fd = accept(H.listen_fd, (struct sockaddr *)&addr, &len);
    conn_t *c;
    if (fd < 0) {
        return;
    }
    getnameinfo((struct sockaddr *)&addr, len, host, sizeof host, serv, sizeof serv,
                NI_NUMERICHOST | NI_NUMERICSERV);
    if (H.n_conns >= MAX_CONNECTIONS) {
        event("refused", "peer", "s", host, "why", "s", "8 connections open", (char *)NULL);
        close(fd);
        return;
    }
    setsockopt(fd, IPPROTO_TCP, TCP_NODELAY, &one, sizeof one);
    fcntl(fd, F_SETFL, fcntl(fd, F_GETFL) | O_NONBLOCK);
    for (c = H.conns; c->fd >= 0; ++c) {
    }
    ++H.n_conns;
    memset(c, 0, sizeof *c);
    c->fd = fd;
    snprintf(c->peer, sizeof c->peer, "('%s', %s)", host, serv);
    c->connected = c->last_heard = now_ns();
    dbfw_decoder_init(&c->dec);
    event("connect", "peer", "s", c->peer, (char *)NULL);
}

/* The connection whose bytes the core now reads. */
static void bind_link(int i) {
    if (H.link == i) {
        return;
    }
    if (H.link >= 0) {
        dbfw_link_lost(); /* it held nothing (not ready): only its half-read frame goes */
    }
    pthread_mutex_lock(&H.core_mx);
    H.tx_len = H.tx_head = 0;
    ++H.tx_gen;
    H.link = i;
    H.link_broken = 0;
    pthread_mutex_unlock(&H.core_mx);
    H.close_why[0] = '\0';
}

/* After bytes reached the core: a connection whose HELLO was just accepted holds the board. */
static void check_holder(void) {
    if (H.link < 0 || !dbfw_ready() || H.holder == H.link) {
        return;
    }
    H.holder = H.link;
    if (H.reset_on_connect) {
        pthread_mutex_lock(&H.core_mx);
        host_plant_reset();
        dbfw_counters_restart();
        pthread_mutex_unlock(&H.core_mx);
    }
}

static void to_core(const uint8_t *data, size_t n) {
    while (n) {
        uint16_t chunk = (uint16_t)(n > 4096 ? 4096 : n);
        dbfw_serial_rx(data, chunk);
        data += chunk;
        n -= chunk;
        check_holder();
    }
    flush_tx();
}

static void send_direct(conn_t *c, uint8_t type, uint8_t seq, uint8_t code, const char *msg) {
    uint8_t payload[DBFW_MAX_PAYLOAD], frame[DBFW_MAX_FRAME];
    size_t n = strlen(msg);
    uint16_t len;
    if (n > DBFW_MAX_PAYLOAD - 1) {
        n = DBFW_MAX_PAYLOAD - 1;
    }
    payload[0] = code;
    memcpy(payload + 1, msg, n);
    len = dbfw_encode_frame(type, seq, payload, (uint8_t)(n + 1), frame);
    event("error", "code", "s", error_name(code), "message", "s", msg, (char *)NULL);
    if (send(c->fd, frame, len, MSG_NOSIGNAL) < 0) {
        /* the connection is going; its next read says so */
    }
}

/* A frame from a connection that does not hold the board (decoded by the port). */
typedef struct {
    int index;
    int became_link;
} other_ctx;

static void on_other_frame(void *vctx, const dbfw_frame *f) {
    other_ctx *ctx = (other_ctx *)vctx;
    conn_t *c = &H.conns[ctx->index];
    int64_t now = now_ns();
    int holder_active = H.holder >= 0 && H.holder == H.link && dbfw_ready();
    uint8_t frame[DBFW_MAX_FRAME];
    uint16_t len;
    char msg[160];
    if (!f->crc_ok || ctx->became_link) {
        return;
    }
    c->last_heard = now;
    if (f->type == DBFW_T_HELLO) {
        c->said_hello = 1;
        if (holder_active) {
            conn_t *h = &H.conns[H.holder];
            int64_t silent = now - h->last_heard;
            if (silent <= IDLE_TIMEOUT_NS) {
                snprintf(msg, sizeof msg, "another host holds the board (connected %.1f s ago, "
                         "last heard %.0f ms ago); try again when it leaves",
                         (double)(now - h->connected) * 1e-9, (double)silent * 1e-6);
                send_direct(c, DBFW_T_ERROR, f->seq, DBFW_E_BUSY, msg);
                return;
            }
            snprintf(msg, sizeof msg, "silent for %.1f s while another host asked for the board",
                     (double)silent * 1e-9);
            drop_conn(H.holder, msg);
        }
    } else if (holder_active) {
        send_direct(c, DBFW_T_ERROR, f->seq, DBFW_E_BUSY, "another host holds the board");
        return;
    }
    bind_link(ctx->index);
    ctx->became_link = 1;
    len = dbfw_encode_frame(f->type, f->seq, f->payload, f->len, frame);
    to_core(frame, len);
}

static void on_readable(int i) {
    uint8_t buf[4096];
    ssize_t n = recv(H.conns[i].fd, buf, sizeof buf, 0);
    if (n == 0) {
        drop_conn(i, "host closed the connection");
        return;
    }
    if (n < 0) {
        if (errno != EAGAIN && errno != EWOULDBLOCK && errno != EINTR) {
            char why[96];
            snprintf(why, sizeof why, "connection error: %s", strerror(errno));
            drop_conn(i, why);
        }
        return;
    }
    H.conns[i].last_heard = now_ns();
    if (i == H.link) {
        to_core(buf, (size_t)n);
        return;
    }
    {
        other_ctx ctx;
        ssize_t k;
        ctx.index = i;
        ctx.became_link = 0;
        for (k = 0; k < n; ++k) {
            dbfw_decoder_push(&H.conns[ctx.index].dec, buf[k], on_other_frame, &ctx);
            if (ctx.became_link) {
                /* the rest goes to the core as it came */
                conn_t *c = &H.conns[ctx.index];
                uint8_t rest[DBFW_MAX_FRAME];
                uint16_t len = c->dec.len;
                memcpy(rest, c->dec.buf, len);
                dbfw_decoder_init(&c->dec);
                to_core(rest, len);
                to_core(buf + k + 1, (size_t)(n - k - 1));
                break;
            }
        }
    }
}

static void housekeeping(int64_t now) {
    int i;
    if (H.link >= 0 && (H.link_broken || H.close_link)) {
        char why[96];
        flush_tx();
        snprintf(why, sizeof why, "%s", H.link_broken ? "connection error: send failed"
                                                     : H.close_why);
        H.close_link = 0;
        drop_conn(H.link, why);
    }
    for (i = 0; i < MAX_CONNECTIONS; ++i) {
        conn_t *c = &H.conns[i];
        if (c->fd < 0 || (i == H.holder && dbfw_ready())) {
            continue;
        }
        if (now - c->last_heard > HELLO_TIMEOUT_NS) {
            drop_conn(i, c->said_hello ? "silent for 2 s without holding the board"
                                       : "no HELLO within 2 s");
        }
    }
}

/* ---- the program ------------------------------------------------------------------------- */
static void on_signal(int sig) {
    char c = 1;
    (void)sig;
    stop_requested = 1;
    if (write(H.wake[1], &c, 1) < 0) {
        /* the loop polls the flag anyway */
    }
}

static void usage(FILE *f) {
    fprintf(f,
            "usage: board-host --listen HOST:PORT [--lockstep] [--reset-on-connect]\n"
            "                  [--protocol N] [--fault KIND:AT[:COUNT]]... [--events FILE]\n"
            "                  [--timing FILE] [--origin C1,C2,...] [--start C1,C2,...]\n"
            "                  [--spin-us US] [--allow-remote]\n"
            "Serve the board firmware over TCP (the rig protocol, docs/rig-protocol.md), with\n"
            "the exported plant step as the hardware. It listens on loopback only unless\n"
            "--allow-remote is given; port 0 picks a free port (the first line says which).\n");
}

static int bad(const char *what) {
    fprintf(stderr, "error: %s\n", what);
    return 2;
}

static int parse_counts(const char *text, double out[DBFW_N_COUNTERS]) {
    const char *s = text;
    int i;
    for (i = 0; i < DBFW_N_COUNTERS; ++i) {
        char *end;
        out[i] = strtod(s, &end);
        if (end == s || !(out[i] == out[i]) || out[i] > 1e12 || out[i] < -1e12) {
            return 1;
        }
        s = end;
        if (i + 1 < DBFW_N_COUNTERS) {
            if (*s != ',') {
                return 1;
            }
            ++s;
        }
    }
    return *s != '\0';
}

static int is_loopback(const struct sockaddr *sa) {
    if (sa->sa_family == AF_INET) {
        const struct sockaddr_in *in = (const struct sockaddr_in *)(const void *)sa;
        return (ntohl(in->sin_addr.s_addr) >> 24) == 127u;
    }
    if (sa->sa_family == AF_INET6) {
        const struct sockaddr_in6 *in6 = (const struct sockaddr_in6 *)(const void *)sa;
        static const unsigned char loop6[16] = {0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 1};
        const unsigned char *b = in6->sin6_addr.s6_addr;
        static const unsigned char mapped[12] = {0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0xFF, 0xFF};
        return memcmp(b, loop6, 16) == 0 || (memcmp(b, mapped, 12) == 0 && b[12] == 127u);
    }
    return 0;
}

static int write_timing(void) {
    FILE *f;
    uint32_t k, first;
    if (!H.timing_path || !H.t_wake) {
        return 0;
    }
    f = fopen(H.timing_path, "w");
    if (!f) {
        fprintf(stderr, "failed: cannot write %s: %s\n", H.timing_path, strerror(errno));
        return 1;
    }
    fprintf(f, "# board-host timing: one line per tick: wake time (ns, monotonic), the\n"
               "# interrupt's own compute time (ns), 1 while an on-board move runs\n"
               "# period_ns %lld ticks %llu missed %llu timer %s\n",
            (long long)H.period_ns, (unsigned long long)H.ticks, (unsigned long long)H.missed,
            H.rt ? "SCHED_FIFO" : "SCHED_OTHER");
    first = H.n_timing < TIMING_MAX ? 0u : (uint32_t)(H.ticks % TIMING_MAX);
    for (k = 0; k < H.n_timing; ++k) {
        uint32_t i = (first + k) % TIMING_MAX;
        fprintf(f, "%lld %lld %u\n", (long long)H.t_wake[i], (long long)H.t_isr[i],
                (unsigned)H.t_armed[i]);
    }
    return fclose(f) != 0;
}

int main(int argc, char **argv) {
    const char *listen_at = "127.0.0.1:5555";
    const char *events_path = NULL;
    int allow_remote = 0, i, rc = 0, one = 1;
    double origin[DBFW_N_COUNTERS], start[DBFW_N_COUNTERS];
    int have_origin = 0, have_start = 0;
    dbfw_options opt;
    char host[256], port_text[16], bound[64];
    const char *colon;
    struct addrinfo hints, *res = NULL, *ai;
    struct sockaddr_storage addr;
    socklen_t alen = sizeof addr;
    struct sigaction sa;
    sigset_t block, old;
    struct sched_param sp;
    struct {
        uint8_t kind;
        uint32_t at, count;
    } faults[DBFW_MAX_FAULTS];
    int n_faults = 0;

    memset(&H, 0, sizeof H);
    H.spin_ns = DEFAULT_SPIN_NS;
    H.link = H.holder = -1;
    for (i = 0; i < MAX_CONNECTIONS; ++i) {
        H.conns[i].fd = -1;
    }
    H.protocol = DBFW_PROTOCOL_MAX;
    H.t0 = now_ns();
    for (i = 1; i < argc; ++i) {
        const char *a = argv[i];
        const char *v = i + 1 < argc ? argv[i + 1] : NULL;
        if (!strcmp(a, "--help") || !strcmp(a, "-h")) {
            usage(stdout);
            return 0;
        } else if (!strcmp(a, "--lockstep")) {
            H.lockstep = 1;
        } else if (!strcmp(a, "--reset-on-connect")) {
            H.reset_on_connect = 1;
        } else if (!strcmp(a, "--allow-remote")) {
            allow_remote = 1;
        } else if (v && !strcmp(a, "--listen")) {
            listen_at = v;
            ++i;
        } else if (v && !strcmp(a, "--events")) {
            events_path = v;
            ++i;
        } else if (v && !strcmp(a, "--timing")) {
            H.timing_path = v;
            ++i;
        } else if (v && !strcmp(a, "--spin-us")) {
            char *end;
            long us = strtol(v, &end, 10);
            if (*end || us < 0 || us > 1000) {
                return bad("--spin-us must be a whole number of microseconds in 0..1000");
            }
            H.spin_ns = (int64_t)us * 1000;
            ++i;
        } else if (v && !strcmp(a, "--protocol")) {
            char *end;
            long p = strtol(v, &end, 10);
            if (*end || p < 1 || p > DBFW_PROTOCOL_MAX) {
                return bad("--protocol must be one of 1, 2, 3");
            }
            H.protocol = (uint8_t)p;
            ++i;
        } else if (v && !strcmp(a, "--origin")) {
            if (parse_counts(v, origin)) {
                return bad("--origin must be one count per counter, comma-separated");
            }
            have_origin = 1;
            ++i;
        } else if (v && !strcmp(a, "--start")) {
            if (parse_counts(v, start)) {
                return bad("--start must be one count per counter, comma-separated");
            }
            have_start = 1;
            ++i;
        } else if (v && !strcmp(a, "--fault")) {
            char kind[8] = "";
            unsigned long at = 0, count = 1;
            int got = sscanf(v, "%7[a-z]:%lu:%lu", kind, &at, &count);
            uint8_t k = !strcmp(kind, "drop") ? DBFW_FAULT_DROP
                        : !strcmp(kind, "crc") ? DBFW_FAULT_CRC
                        : !strcmp(kind, "close") ? DBFW_FAULT_CLOSE : 0;
            if (got < 2 || !k || at < 1 || count < 1 || n_faults >= (int)DBFW_MAX_FAULTS) {
                return bad("--fault must be KIND:AT[:COUNT] with KIND one of drop, crc, close "
                           "and AT, COUNT at least 1");
            }
            faults[n_faults].kind = k;
            faults[n_faults].at = (uint32_t)at;
            faults[n_faults].count = (uint32_t)count;
            ++n_faults;
            ++i;
        } else {
            usage(stderr);
            fprintf(stderr, "error: unknown or incomplete option '%s'\n", a);
            return 2;
        }
    }

    /* where to listen: loopback only unless told otherwise */
    colon = strrchr(listen_at, ':');
    if (!colon || colon == listen_at || (size_t)(colon - listen_at) >= sizeof host ||
        strlen(colon + 1) >= sizeof port_text || !colon[1]) {
        return bad("--listen must be HOST:PORT (for example 127.0.0.1:5555)");
    }
    memcpy(host, listen_at, (size_t)(colon - listen_at));
    host[colon - listen_at] = '\0';
    if (host[0] == '[') {
        size_t n = strlen(host);
        if (n < 2 || host[n - 1] != ']') {
            return bad("--listen must be HOST:PORT");
        }
        memmove(host, host + 1, n - 2);
        host[n - 2] = '\0';
    }
    strcpy(port_text, colon + 1);
    {
        char *end;
        long p = strtol(port_text, &end, 10);
        if (*end || p < 0 || p > 65535) {
            return bad("--listen port must be a number in 0..65535");
        }
    }
    memset(&hints, 0, sizeof hints);
    hints.ai_family = AF_UNSPEC;
    hints.ai_socktype = SOCK_STREAM;
    hints.ai_flags = AI_PASSIVE;
    if (getaddrinfo(host, port_text, &hints, &res) != 0 || !res) {
        fprintf(stderr, "error: --listen host '%s' does not resolve\n", host);
        return 2;
    }
    for (ai = res; ai; ai = ai->ai_next) {
        if (!allow_remote && !is_loopback(ai->ai_addr)) {
            fprintf(stderr, "error: refusing to listen on %s: board-host listens on loopback "
                    "only (127.0.0.1 or ::1) unless --allow-remote is given\n", host);
            freeaddrinfo(res);
            return 2;
        }
    }
    if (events_path) {
        H.events = fopen(events_path, "a");
        if (!H.events) {
            fprintf(stderr, "error: cannot open --events %s: %s\n", events_path,
                    strerror(errno));
            freeaddrinfo(res);
            return 2;
        }
    }
    if (H.timing_path) {
        H.t_wake = calloc(TIMING_MAX, sizeof *H.t_wake); /* the host build only, at start */
        H.t_isr = calloc(TIMING_MAX, sizeof *H.t_isr);
        H.t_armed = calloc(TIMING_MAX, 1);
        if (!H.t_wake || !H.t_isr || !H.t_armed) {
            fprintf(stderr, "failed: out of memory for --timing\n");
            return 1;
        }
    }
    H.listen_fd = socket(res->ai_family, SOCK_STREAM, 0);
    if (H.listen_fd < 0 ||
        setsockopt(H.listen_fd, SOL_SOCKET, SO_REUSEADDR, &one, sizeof one) != 0 ||
        bind(H.listen_fd, res->ai_addr, res->ai_addrlen) != 0 ||
        listen(H.listen_fd, MAX_CONNECTIONS) != 0) {
        fprintf(stderr, "failed: cannot listen on %s: %s\n", listen_at, strerror(errno));
        freeaddrinfo(res);
        return 1;
    }
    freeaddrinfo(res);
    fcntl(H.listen_fd, F_SETFL, fcntl(H.listen_fd, F_GETFL) | O_NONBLOCK);
    getsockname(H.listen_fd, (struct sockaddr *)&addr, &alen);
    getnameinfo((struct sockaddr *)&addr, alen, bound, sizeof bound, port_text,
                sizeof port_text, NI_NUMERICHOST | NI_NUMERICSERV);

    /* the board */
    pthread_mutex_init(&H.core_mx, NULL);
    pthread_mutex_init(&H.timer_mx, NULL);
    pthread_cond_init(&H.timer_cv, NULL);
    host_plant_configure(have_origin ? origin : NULL, have_start ? start : NULL);
    opt.max_version = H.protocol;
    opt.lockstep = (uint8_t)H.lockstep;
    dbfw_init(&opt);
    for (i = 0; i < n_faults; ++i) {
        dbfw_add_fault(faults[i].kind, faults[i].at, faults[i].count);
    }

    /* signals: SIGINT/SIGTERM end the program (main thread); SIGUSR1 wakes the timer */
    if (pipe(H.wake) != 0) {
        fprintf(stderr, "failed: pipe: %s\n", strerror(errno));
        return 1;
    }
    fcntl(H.wake[0], F_SETFL, fcntl(H.wake[0], F_GETFL) | O_NONBLOCK);
    fcntl(H.wake[1], F_SETFL, fcntl(H.wake[1], F_GETFL) | O_NONBLOCK);
    memset(&sa, 0, sizeof sa);
    sa.sa_handler = on_usr1;
    sigemptyset(&sa.sa_mask);
    sigaction(SIGUSR1, &sa, NULL);
    sa.sa_handler = on_signal;
    sigaction(SIGINT, &sa, NULL);
    sigaction(SIGTERM, &sa, NULL);
    sa.sa_handler = SIG_IGN;
    sigaction(SIGPIPE, &sa, NULL);
    sigemptyset(&block);
    sigaddset(&block, SIGINT);
    sigaddset(&block, SIGTERM);
    pthread_sigmask(SIG_BLOCK, &block, &old); /* the timer thread never takes them */
    if (pthread_create(&H.timer, NULL, timer_main, NULL) != 0) {
        fprintf(stderr, "failed: cannot start the timer thread\n");
        return 1;
    }
    pthread_sigmask(SIG_SETMASK, &old, NULL);
    memset(&sp, 0, sizeof sp);
    sp.sched_priority = sched_get_priority_min(SCHED_FIFO) + 10;
    H.rt = pthread_setschedparam(H.timer, SCHED_FIFO, &sp) == 0;

    event("listen", "host", "s", bound, "port", "i", atol(port_text), "mode", "s",
          H.lockstep ? "lockstep" : "wall-clock", "protocol", "i", (long)H.protocol,
          "plant", "s", host_plant_kind(), (char *)NULL);
    printf("listening on %s:%s (%s, dt %g ms, protocol %u, controller %016llx, %s plant, "
           "timer %s)\n",
           bound, port_text, H.lockstep ? "lock-step" : "wall-clock",
           DBFW_DT_DEFAULT_US * 1e-3, (unsigned)H.protocol,
           (unsigned long long)DBFW_CONTROLLER_HASH, host_plant_kind(),
           H.rt ? "SCHED_FIFO" : "SCHED_OTHER");
    fflush(stdout);

    while (!stop_requested) {
        struct pollfd fds[2 + MAX_CONNECTIONS];
        int slot[2 + MAX_CONNECTIONS];
        int nfds = 0, more, timeout_ms;
        fds[nfds].fd = H.listen_fd;
        fds[nfds++].events = POLLIN;
        fds[nfds].fd = H.wake[0];
        fds[nfds++].events = POLLIN;
        more = dbfw_poll(); /* lock-step: an on-board move's next samples */
        flush_tx();
        pthread_mutex_lock(&H.core_mx);
        i = H.tx_len > 0;
        pthread_mutex_unlock(&H.core_mx);
        for (slot[0] = 0; slot[0] < MAX_CONNECTIONS; ++slot[0]) {
            int k = slot[0];
            if (H.conns[k].fd < 0) {
                continue;
            }
            slot[nfds] = k;
            fds[nfds].fd = H.conns[k].fd;
            fds[nfds++].events = (short)(POLLIN | (k == H.link && i ? POLLOUT : 0));
        }
        timeout_ms = more ? 0 : (int)(MAIN_WAKE_NS / 1000000);
        if (poll(fds, (nfds_t)nfds, timeout_ms) < 0 && errno != EINTR) {
            fprintf(stderr, "failed: poll: %s\n", strerror(errno));
            rc = 1;
            break;
        }
        if (fds[0].revents & POLLIN) {
            accept_conn();
        }
        if (fds[1].revents & POLLIN) { /* a signal, or frames the interrupt queued */
            char sink[64];
            while (read(H.wake[0], sink, sizeof sink) > 0) {
            }
            flush_tx();
        }
        for (i = 2; i < nfds; ++i) {
            int k = slot[i];
            if (H.conns[k].fd != fds[i].fd) {
                continue; /* dropped meanwhile */
            }
            if (fds[i].revents & POLLOUT) {
                flush_tx();
            }
            if (fds[i].revents & (POLLIN | POLLHUP | POLLERR)) {
                on_readable(k);
            }
        }
        housekeeping(now_ns());
    }

    /* the end: command 0, close every connection, stop the timer */
    dbfw_shutdown();
    flush_tx();
    for (i = 0; i < MAX_CONNECTIONS; ++i) {
        if (H.conns[i].fd >= 0) {
            drop_conn(i, "board-host stopped");
        }
    }
    pthread_mutex_lock(&H.timer_mx);
    H.timer_stop = 1;
    pthread_cond_signal(&H.timer_cv);
    pthread_mutex_unlock(&H.timer_mx);
    pthread_kill(H.timer, SIGUSR1);
    pthread_join(H.timer, NULL);
    {
        long dac0 = (long)H.dac[0];
        event("stopped", "dac", "i", dac0, "ticks", "i", (long)H.ticks, "missed", "i",
              (long)H.missed, (char *)NULL);
        fprintf(stderr, "board-host stopped: DAC at %ld after %llu ticks (%llu missed)\n", dac0,
                (unsigned long long)H.ticks, (unsigned long long)H.missed);
    }
    if (write_timing()) {
        rc = 1;
    }
    if (H.events) {
        fclose(H.events);
    }
    close(H.listen_fd);
    return rc;
}
