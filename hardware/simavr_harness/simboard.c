/* morphsurf simulated board: the firmware ELF on libsimavr (ATmega328P, 16 MHz).
 *
 * UART0 is bridged to a pseudo-terminal (one per run; optionally symlinked to --link PATH).
 * The ten servo pins of protocol_gen.h are watched through their IRQs: each pulse width is
 * measured in CPU cycles and drives a Firgelli L12-I model (position follows the commanded
 * position at up to MS_ACT_SPEED). Time is simulated time. In stepped mode (--speed 0, the
 * default) the simulation advances only on `run`, while UART bytes are pending, and for a
 * grace period after the last UART byte, so a test paces itself on simulated time.
 *
 * Control: one command per line on stdin, one reply line on stdout:
 *   run MS | time | state | reset_stats | pace SPEED | unplug | reset | law | ram | quit
 * `time` also gives rx= (the instant the last byte from the pty entered the UART); `reset`
 * resets the CPU as the reset pin would (RAM and I/O cleared, EEPROM kept), while simulated
 * time, the pty and the actuator models go on. `law` reports the firmware's law evaluations,
 * timed in cycles on its marker pin (raised for each evaluation); `law_reset` restarts that
 * record; `ram` the longest run of SRAM bytes still holding the firmware's paint pattern.
 * The board may run another AVR (--mcu) with its own pin mapping (--pins, --marker: port
 * letter and bit, e.g. D2 or E4). The firmware sleeps when idle; a sleeping CPU skips to its
 * next event, so simulated time is cheap when nothing happens. Stepped mode does not pause
 * during a law evaluation (marker high), as it does not while UART bytes are pending.
 */
#define _GNU_SOURCE
#include <errno.h>
#include <fcntl.h>
#include <poll.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <termios.h>
#include <time.h>
#include <unistd.h>

#include <simavr/sim_avr.h>
#include <simavr/sim_elf.h>
#include <simavr/sim_irq.h>
#include <simavr/sim_cycle_timers.h>
#include <simavr/avr_ioport.h>
#include <simavr/avr_uart.h>
#include <simavr/avr_extint.h>

#include "protocol_gen.h"

#define F_CPU_HZ 16000000ULL
#define RXBUF (1 << 20)

typedef struct {
    int level;
    avr_cycle_count_t rise;
    double width_us;     /* last complete pulse */
    double cmd_mm;       /* position commanded by the last pulse */
    double pos_mm;       /* actuator model position */
    avr_cycle_count_t updated;
    uint64_t npulse;
    double minw, maxw, minpos, maxpos;
} channel_t;

static avr_t *avr;
static FILE *ctl;
static channel_t ch[MS_N_ACT];
/* law evaluations timed on the marker pin */
static int marker_level;
static avr_cycle_count_t marker_rise;
static unsigned long long law_n, law_last, law_max, law_min, law_total;
#define PAINT 0xC5
static double frame_w[MS_N_ACT];     /* all widths of the last complete pulse frame */
static double speed_mm_s = MS_ACT_SPEED / 10.0;
static double stroke_mm = MS_STROKE / 10.0;
static int master = -1, slave = -1;
static char ptyname[128], linkpath[512];
static uint8_t *rxq;                 /* bytes from the pty waiting for the AVR */
static size_t rx_head, rx_tail;
static uint8_t txq[1 << 20];         /* bytes from the AVR waiting for the pty */
static size_t tx_len;
static int xon, feeding;
static avr_irq_t *uart_in;
static avr_cycle_count_t last_activity, byte_cycles, grace_cycles;
static int trace;                    /* --trace: every UART byte with its cycle, on stderr */
static double pace_speed;            /* 0: stepped */
static struct timespec pace_wall0;
static avr_cycle_count_t pace_cyc0;
/* avr_reset() restarts the cycle counter: simulated time is base_cycles + avr->cycle. */
static avr_cycle_count_t base_cycles, last_rx_cycle;

static unsigned long long now_ns(avr_cycle_count_t cycle) {
    return (unsigned long long)((base_cycles + cycle) * 1000ULL / 16ULL);
}

static void model_advance(channel_t *c) {
    double dt = (double)(avr->cycle - c->updated) / F_CPU_HZ;
    double step = speed_mm_s * dt, d = c->cmd_mm - c->pos_mm;
    c->pos_mm += d > step ? step : (d < -step ? -step : d);
    if (c->pos_mm < 0) c->pos_mm = 0;           /* mechanical end stops */
    if (c->pos_mm > stroke_mm) c->pos_mm = stroke_mm;
    c->updated = avr->cycle;
    if (c->pos_mm < c->minpos) c->minpos = c->pos_mm;
    if (c->pos_mm > c->maxpos) c->maxpos = c->pos_mm;
}

static void reset_stats(void) {
    for (int k = 0; k < MS_N_ACT; k++) {
        model_advance(&ch[k]);
        ch[k].npulse = 0;
        ch[k].minw = 1e9; ch[k].maxw = -1e9;
        ch[k].minpos = ch[k].maxpos = ch[k].pos_mm;
    }
}

static void pin_hook(avr_irq_t *irq, uint32_t value, void *param) {
    (void)irq;
    channel_t *c = &ch[(intptr_t)param];
    int v = value ? 1 : 0;
    if (v == c->level) return;
    c->level = v;
    if (v) { c->rise = avr->cycle; return; }
    double w = (double)(avr->cycle - c->rise) * 1e6 / F_CPU_HZ;
    model_advance(c);
    c->width_us = w;
    c->cmd_mm = (w - MS_PULSE_MIN_US) / (MS_PULSE_MAX_US - MS_PULSE_MIN_US) * stroke_mm;
    c->npulse++;
    if (w < c->minw) c->minw = w;
    if (w > c->maxw) c->maxw = w;
    if ((intptr_t)param == MS_N_ACT - 1)  /* channels pulse in index order: a frame is done */
        for (int k = 0; k < MS_N_ACT; k++) frame_w[k] = ch[k].width_us;
}

static void marker_hook(avr_irq_t *irq, uint32_t value, void *param) {
    (void)irq; (void)param;
    int v = value ? 1 : 0;
    if (v == marker_level) return;
    marker_level = v;
    last_activity = avr->cycle;      /* the reply follows an evaluation: the grace starts here */
    if (v) { marker_rise = avr->cycle; return; }
    unsigned long long c = avr->cycle - marker_rise;
    law_n++;
    law_last = c;
    law_total += c;
    if (c > law_max) law_max = c;
    if (!law_min || c < law_min) law_min = c;
}

static void law_reset(void) { law_n = law_last = law_max = law_min = law_total = 0; }

/* The longest run of SRAM bytes still holding the paint pattern: (start address, length). */
static void ram_scan(unsigned *start, unsigned *len) {
    unsigned best = 0, best_at = 0, run = 0;
    for (unsigned a = avr->ioend + 1; a <= avr->ramend; a++) {
        if (avr->data[a] == PAINT) {
            if (++run > best) { best = run; best_at = a + 1 - run; }
        } else run = 0;
    }
    *start = best_at;
    *len = best;
}

static void sleep_none(avr_t *a, avr_cycle_count_t how_long) { (void)a; (void)how_long; }
static avr_cycle_count_t wake_timer(avr_t *a, avr_cycle_count_t when, void *param) {
    (void)a; (void)when; (void)param;
    return 0;
}

static int parse_pin(const char *s, char *port, int *bit) {
    if (!s || s[0] < 'A' || s[0] > 'L' || s[1] < '0' || s[1] > '7') return -1;
    *port = s[0];
    *bit = s[1] - '0';
    return 0;
}

static void uart_out_hook(avr_irq_t *irq, uint32_t value, void *param) {
    (void)irq; (void)param;
    if (tx_len < sizeof(txq)) txq[tx_len++] = (uint8_t)value;
    if (trace) fprintf(stderr, "tx %llu %02x\n", (unsigned long long)avr->cycle, value & 0xFF);
    last_activity = avr->cycle;
}
static void xon_hook(avr_irq_t *irq, uint32_t v, void *p) { (void)irq; (void)v; (void)p; xon = 1; }
static void xoff_hook(avr_irq_t *irq, uint32_t v, void *p) { (void)irq; (void)v; (void)p; xon = 0; }

/* One byte per byte-time into the UART, like a real line at the baud rate. */
static avr_cycle_count_t feed_timer(avr_t *a, avr_cycle_count_t when, void *param) {
    (void)a; (void)param;
    if (rx_head == rx_tail) { feeding = 0; return 0; }
    if (xon) {
        avr_raise_irq(uart_in, rxq[rx_head]);
        last_rx_cycle = base_cycles + avr->cycle;
        if (trace) fprintf(stderr, "rx %llu %02x\n", (unsigned long long)avr->cycle, rxq[rx_head]);
        rx_head = (rx_head + 1) % RXBUF;
        last_activity = avr->cycle;
    }
    return when + byte_cycles;
}

static void start_feeding(void) {
    if (!feeding && rx_head != rx_tail) {
        feeding = 1;
        avr_cycle_timer_register(avr, byte_cycles, feed_timer, NULL);
    }
}

static int open_pty(void) {
    master = posix_openpt(O_RDWR | O_NOCTTY);
    if (master < 0 || grantpt(master) || unlockpt(master)) return -1;
    snprintf(ptyname, sizeof ptyname, "%s", ptsname(master));
    slave = open(ptyname, O_RDWR | O_NOCTTY);  /* held open: a client may come and go */
    if (slave < 0) return -1;
    struct termios t;
    tcgetattr(slave, &t);
    cfmakeraw(&t);
    tcsetattr(slave, TCSANOW, &t);
    fcntl(master, F_SETFL, fcntl(master, F_GETFL) | O_NONBLOCK);
    if (linkpath[0]) {
        unlink(linkpath);
        if (symlink(ptyname, linkpath)) return -1;
    }
    return 0;
}

static void close_pty(void) {
    if (master >= 0) close(master);
    if (slave >= 0) close(slave);
    master = slave = -1;
    rx_head = rx_tail = 0;
    tx_len = 0;
}

static void flush_tx(void) {
    if (!tx_len || master < 0) return;
    ssize_t n = write(master, txq, tx_len);
    if (n > 0) {
        memmove(txq, txq + n, tx_len - (size_t)n);
        tx_len -= (size_t)n;
    }
}

static void read_pty(void) {
    uint8_t buf[4096];
    for (;;) {
        size_t used = (rx_tail + RXBUF - rx_head) % RXBUF;
        if (used + sizeof buf >= RXBUF) break;
        ssize_t n = read(master, buf, sizeof buf);
        if (n <= 0) break;
        for (ssize_t i = 0; i < n; i++) {
            rxq[rx_tail] = buf[i];
            rx_tail = (rx_tail + 1) % RXBUF;
        }
    }
    start_feeding();
}

static const char *cpu_state(void) {
    return avr->state == cpu_Crashed ? "crashed" : (avr->state == cpu_Done ? "done" : "running");
}

static void print_state(void) {
    fprintf(ctl, "ok t=%llu cpu=%s", now_ns(avr->cycle), cpu_state());
    const char *names[] = {"w", "pos", "minw", "maxw", "minpos", "maxpos", "n", "fw"};
    for (int f = 0; f < 8; f++) {
        fprintf(ctl, " %s=", names[f]);
        for (int k = 0; k < MS_N_ACT; k++) {
            channel_t *c = &ch[k];
            if (f == 1) model_advance(c);
            double v[] = {c->width_us, c->pos_mm, c->minw, c->maxw, c->minpos, c->maxpos,
                          (double)c->npulse, frame_w[k]};
            fprintf(ctl, f == 6 ? "%s%.0f" : "%s%.4f", k ? "," : "", v[f]);
        }
    }
    fprintf(ctl, "\n");
}

/* The reset pin: avr_reset() clears RAM, I/O and the cycle timers and restarts the cycle
 * counter at 0, so move every cycle stamp onto the new count and restart the UART feed. */
static void board_reset(avr_cycle_count_t *run_until) {
    for (int k = 0; k < MS_N_ACT; k++) model_advance(&ch[k]);
    avr_cycle_count_t c = avr->cycle;
    base_cycles += c;
    avr_reset(avr);
    for (int k = 0; k < MS_N_ACT; k++) {
        ch[k].updated = 0;
        ch[k].rise = 0;
        ch[k].level = 0;          /* outputs become inputs: no pulse in progress */
    }
    marker_level = 0;
    last_activity = last_activity > c ? last_activity - c : 0;
    if (*run_until > c) *run_until -= c; else *run_until = 0;
    feeding = 0;
    start_feeding();
}

static int uart_busy(void) {
    return rx_head != rx_tail || avr->cycle < last_activity + grace_cycles || marker_level;
}

static void pace_reset(void) {
    clock_gettime(CLOCK_MONOTONIC, &pace_wall0);
    pace_cyc0 = avr->cycle;
}

static void pace_sleep(void) {
    struct timespec w;
    clock_gettime(CLOCK_MONOTONIC, &w);
    double wall = (w.tv_sec - pace_wall0.tv_sec) + (w.tv_nsec - pace_wall0.tv_nsec) * 1e-9;
    double sim = (double)(avr->cycle - pace_cyc0) / F_CPU_HZ / pace_speed;
    if (sim > wall + 2e-4) usleep((useconds_t)((sim - wall) * 1e6));
}

int main(int argc, char **argv) {
    const char *elf = NULL, *mcu = "atmega328p", *pins = NULL, *marker = "B4";
    double initial_mm = MS_SAFE_HEIGHT / 10.0, grace_ms = 5.0;
    long baud = MS_BAUDRATE;
    for (int i = 1; i < argc; i++) {
        if (!strcmp(argv[i], "--elf") && i + 1 < argc) elf = argv[++i];
        else if (!strcmp(argv[i], "--mcu") && i + 1 < argc) mcu = argv[++i];
        else if (!strcmp(argv[i], "--pins") && i + 1 < argc) pins = argv[++i];
        else if (!strcmp(argv[i], "--marker") && i + 1 < argc) marker = argv[++i];
        else if (!strcmp(argv[i], "--link") && i + 1 < argc) snprintf(linkpath, sizeof linkpath, "%s", argv[++i]);
        else if (!strcmp(argv[i], "--initial-mm") && i + 1 < argc) initial_mm = atof(argv[++i]);
        else if (!strcmp(argv[i], "--grace-ms") && i + 1 < argc) grace_ms = atof(argv[++i]);
        else if (!strcmp(argv[i], "--speed") && i + 1 < argc) pace_speed = atof(argv[++i]);
        else if (!strcmp(argv[i], "--baud") && i + 1 < argc) baud = atol(argv[++i]);
        else if (!strcmp(argv[i], "--trace")) trace = 1;
        else { fprintf(stderr, "usage: %s --elf FILE [--mcu NAME] [--pins P0,P1,...] [--marker PB] [--link PATH] [--initial-mm MM] [--grace-ms MS] [--speed X] [--baud B] [--trace]\n", argv[0]); return 2; }
    }
    if (!elf) { fprintf(stderr, "--elf is required\n"); return 2; }
    /* Replies go to the original stdout; simavr's own messages (it logs to stdout) to stderr. */
    ctl = fdopen(dup(1), "w");
    dup2(2, 1);
    setvbuf(ctl, NULL, _IOLBF, 0);
    rxq = malloc(RXBUF);

    elf_firmware_t fw;
    memset(&fw, 0, sizeof fw);
    if (elf_read_firmware(elf, &fw)) { fprintf(stderr, "cannot read %s\n", elf); return 1; }
    snprintf(fw.mmcu, sizeof fw.mmcu, "%s", mcu);  /* Arduino ELFs carry no .mmcu section */
    fw.frequency = F_CPU_HZ;
    avr = avr_make_mcu_by_name(fw.mmcu);
    if (!avr) { fprintf(stderr, "unknown mcu %s\n", mcu); return 1; }
    avr_init(avr);
    avr_load_firmware(avr, &fw);
    avr->log = 1;
    /* The harness paces itself (stepped, or pace_sleep): a sleeping CPU skips to its next
     * event without simavr's own wall-clock sleep. */
    avr->sleep = sleep_none;
    /* Level-trigger polling of the external interrupts on output pins (INT0/INT1 are D2/D3 on
     * the Uno, INT4/INT5 on the Mega) costs a factor ~5 in speed. */
    for (int n = 0; n < 8; n++) avr_extint_set_strict_lvl_trig(avr, n, 0);

    uint32_t flags = 0;
    avr_ioctl(avr, AVR_IOCTL_UART_GET_FLAGS('0'), &flags);
    flags &= ~AVR_UART_FLAG_STDIO;
    avr_ioctl(avr, AVR_IOCTL_UART_SET_FLAGS('0'), &flags);
    uart_in = avr_io_getirq(avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_INPUT);
    avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_OUTPUT), uart_out_hook, NULL);
    avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_OUT_XON), xon_hook, NULL);
    avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_OUT_XOFF), xoff_hook, NULL);
    byte_cycles = (avr_cycle_count_t)(F_CPU_HZ * 10 / baud) + 1;
    grace_cycles = (avr_cycle_count_t)(grace_ms * 1e-3 * F_CPU_HZ);

    const char *pp = pins;
    for (int k = 0; k < MS_N_ACT; k++) {
        char port;
        int bit;
        if (pp) {                      /* --pins: one port letter and bit per channel */
            if (parse_pin(pp, &port, &bit)) { fprintf(stderr, "--pins: bad entry for channel %d\n", k); return 2; }
            pp = strchr(pp, ',');
            if (pp) pp++;
            else if (k < MS_N_ACT - 1) { fprintf(stderr, "--pins: %d entries, need %d\n", k + 1, MS_N_ACT); return 2; }
        } else {                       /* the Uno's Arduino pin numbering */
            int pin = MS_PINS[k];
            port = pin < 8 ? 'D' : (pin < 14 ? 'B' : 'C');
            bit = pin < 8 ? pin : (pin < 14 ? pin - 8 : pin - 14);
        }
        avr_irq_t *irq = avr_io_getirq(avr, AVR_IOCTL_IOPORT_GETIRQ(port), bit);
        if (!irq) { fprintf(stderr, "no port %c on %s\n", port, mcu); return 2; }
        avr_irq_register_notify(irq, pin_hook, (void *)(intptr_t)k);
        ch[k].pos_mm = ch[k].cmd_mm = initial_mm;
    }
    {
        char port;
        int bit;
        if (parse_pin(marker, &port, &bit)) { fprintf(stderr, "--marker: bad pin %s\n", marker); return 2; }
        avr_irq_t *irq = avr_io_getirq(avr, AVR_IOCTL_IOPORT_GETIRQ(port), bit);
        if (!irq) { fprintf(stderr, "no port %c on %s\n", port, mcu); return 2; }
        avr_irq_register_notify(irq, marker_hook, NULL);
    }
    reset_stats();

    if (open_pty()) { perror("pty"); return 1; }
    fprintf(ctl, "ready pty=%s\n", ptyname);

    char line[256];
    size_t line_len = 0;
    avr_cycle_count_t run_until = 0;
    int run_pending = 0, quit = 0;
    pace_reset();
    while (!quit) {
        int active = pace_speed > 0 || run_pending || uart_busy();
        if (active && avr->state != cpu_Crashed && avr->state != cpu_Done) {
            /* 1 ms chunks; 100 us when paced, so the pty sees bytes about when a wire would */
            avr_cycle_count_t end = avr->cycle + (pace_speed > 0 ? F_CPU_HZ / 10000 : F_CPU_HZ / 1000);
            if (run_pending && run_until < end && run_until > avr->cycle) end = run_until;
            /* a sleeping CPU skips to its next event: make the end of this slice one */
            avr_cycle_timer_register(avr, end - avr->cycle, wake_timer, NULL);
            while (avr->cycle < end) {
                int st = avr_run(avr);
                if (st == cpu_Crashed || st == cpu_Done) break;
            }
            if (pace_speed > 0) pace_sleep();
        } else if (avr->state == cpu_Crashed || avr->state == cpu_Done) {
            active = 0;
            if (run_pending) { run_pending = 0; fprintf(ctl, "err cpu=%s t=%llu\n", cpu_state(), now_ns(avr->cycle)); }
        }
        /* Stepped mode reads new input (commands, pty bytes) only when the simulation is
         * paused, so every input lands at a simulated instant that does not depend on wall
         * time: runs are reproducible to the cycle. */
        int listen = pace_speed > 0 || !active;
        struct pollfd p[2] = {{listen ? 0 : -1, POLLIN, 0},
                              {master, (listen ? POLLIN : 0) | (tx_len ? POLLOUT : 0), 0}};
        int timeout = active ? 0 : 100;
        if (poll(p, 2, timeout) < 0 && errno != EINTR) break;
        if (p[1].revents & POLLIN) read_pty();
        if (p[1].revents & POLLOUT || tx_len) flush_tx();
        if (p[0].revents & (POLLIN | POLLHUP)) {
            ssize_t n = read(0, line + line_len, sizeof line - 1 - line_len);
            if (n <= 0) break;  /* the controlling process went away */
            line_len += (size_t)n;
            char *nl;
            while ((nl = memchr(line, '\n', line_len))) {
                *nl = 0;
                double arg = 0;
                if (sscanf(line, "run %lf", &arg) == 1) {
                    run_until = avr->cycle + (avr_cycle_count_t)(arg * 1e-3 * F_CPU_HZ);
                    run_pending = 1;
                } else if (!strcmp(line, "time")) {
                    fprintf(ctl, "ok t=%llu rx=%llu\n", now_ns(avr->cycle), now_ns(last_rx_cycle - base_cycles));
                } else if (!strcmp(line, "reset")) {
                    board_reset(&run_until);
                    fprintf(ctl, "ok t=%llu\n", now_ns(avr->cycle));
                } else if (!strcmp(line, "state")) {
                    print_state();
                } else if (!strcmp(line, "law")) {
                    fprintf(ctl, "ok n=%llu last=%llu max=%llu min=%llu total=%llu busy=%d\n",
                            law_n, law_last, law_max, law_min, law_total, marker_level);
                } else if (!strcmp(line, "law_reset")) {
                    law_reset();
                    fprintf(ctl, "ok\n");
                } else if (!strcmp(line, "ram")) {
                    unsigned start, len;
                    ram_scan(&start, &len);
                    fprintf(ctl, "ok start=%u len=%u ramstart=%u ramend=%u\n", start, len,
                            (unsigned)avr->ioend + 1, (unsigned)avr->ramend);
                } else if (!strcmp(line, "reset_stats")) {
                    reset_stats();
                    fprintf(ctl, "ok\n");
                } else if (sscanf(line, "pace %lf", &arg) == 1) {
                    pace_speed = arg;
                    pace_reset();
                    fprintf(ctl, "ok\n");
                } else if (!strcmp(line, "unplug")) {
                    close_pty();
                    if (open_pty()) { fprintf(ctl, "err pty\n"); } else fprintf(ctl, "ok pty=%s\n", ptyname);
                } else if (!strcmp(line, "quit")) {
                    quit = 1;
                    break;
                } else {
                    fprintf(ctl, "err unknown command '%s'\n", line);
                }
                size_t used = (size_t)(nl - line) + 1;
                memmove(line, nl + 1, line_len - used);
                line_len -= used;
            }
            if (line_len >= sizeof line - 1) line_len = 0;
        }
        if (run_pending && avr->cycle >= run_until) {
            run_pending = 0;
            fprintf(ctl, "ok t=%llu\n", now_ns(avr->cycle));
        }
    }
    if (linkpath[0]) unlink(linkpath);
    close_pty();
    return 0;
}
