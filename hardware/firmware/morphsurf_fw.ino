// morphsurf prototype firmware (Arduino Uno, ATmega328P @ 16 MHz; builds for the Mega 2560 too).
// Drives the ten Firgelli L12-I position inputs with a Timer1 pulse generator, parses the
// COBS/CRC-16 protocol of hardware/protocol_spec.toml (layout in the generated protocol_gen.h)
// and enforces the safety rules whatever the PC sends: clamp to the stroke, slew limit,
// flatness check, and a link watchdog that levels the surface. The link rules: a repeated
// frame (same seq and CRC as the last accepted one) is acknowledged, not applied again; a frame
// whose reply does not fit the transmit buffer is refused with BUSY (never dropped); every boot
// has its own identifier (an EEPROM counter) in PONG and STATUS.
// Law mode (START_LAW): the board runs the control law (law.c, layout in law_gen.h) at its own
// rate from the object states of POSITIONS, holds the surface when they are older than
// MS_LAW_HOLD_AFTER_MS and levels it after MS_LAW_LEVEL_AFTER_MS, drives the actuators with it
// when the law layout is the prototype's, and reports the heights in LAW_OUTPUT.
#include <avr/eeprom.h>
#include <avr/pgmspace.h>
#include <avr/sleep.h>
#include <util/crc16.h>
#include <util/atomic.h>
#include <string.h>
#include "protocol_gen.h"
#include "law.h"

// ---------------------------------------------------------------- pulse generator (Timer1)
// Prescaler 8: one tick = 0.5 us. Channel k's pulse starts at the start of its slot (2 ms),
// so ten pulses of at most 2 ms fill one 20 ms frame. The compare interrupt is armed
// EARLY_TICKS before each edge and spins on TCNT1 to the exact tick, so the latency of other
// interrupts (UART) does not reach the pulse widths. A rise closer than GUARD_TICKS to the
// previous fall is delayed (this moves the pulse's phase, never its width).
#define TICKS_PER_US 2
#define SLOT_TICKS ((uint16_t)(MS_FRAME_US / MS_N_ACT * TICKS_PER_US))
#define EARLY_TICKS 32
#define MERGE_TICKS 80
#define GUARD_TICKS 40
static_assert(MS_FRAME_US / MS_N_ACT >= MS_PULSE_MAX_US, "a slot must hold the longest pulse");

static volatile uint8_t *pin_port[MS_N_ACT];
static uint8_t pin_mask[MS_N_ACT];
static uint16_t pulse_ticks[MS_N_ACT];           // widths of the frame being sent (ISR only)
static volatile uint16_t pulse_next[MS_N_ACT];   // next frame's widths, from the main loop
static volatile uint8_t pulse_new;               // pulse_next complete: latch at frame start
static volatile uint8_t frame_pending;           // pulse frames ended, not yet handled by the loop
static volatile uint32_t frame_count;
static uint8_t isr_ch, isr_high;
static uint16_t isr_next, isr_slot;
// Timer1 extended to 32 bits (0.5 us ticks, wraps after 35 min): the compare interrupt runs at
// every edge, at least every 2.2 ms, far within one 32.8 ms turn of TCNT1.
static volatile uint32_t time_base;              // 32-bit time at TCNT1 = time_base16
static volatile uint16_t time_base16;

static uint32_t now_ticks() {
    uint32_t t;
    ATOMIC_BLOCK(ATOMIC_RESTORESTATE) { t = time_base + (uint16_t)(TCNT1 - time_base16); }
    return t;
}

ISR(TIMER1_COMPA_vect) {
    {
        const uint16_t c = TCNT1;
        time_base += (uint16_t)(c - time_base16);
        time_base16 = c;
    }
    for (;;) {
        const uint16_t t = isr_next;
        volatile uint8_t *port = pin_port[isr_ch];
        const uint8_t mask = pin_mask[isr_ch];
        const uint8_t high = isr_high;
        while ((int16_t)(TCNT1 - t) < 0) {
        }
        if (!high) {
            *port |= mask;
            isr_high = 1;
            isr_next = t + pulse_ticks[isr_ch];
            if (isr_ch == MS_N_ACT - 1 && pulse_new) {
                // Whole frames only: every channel of a frame comes from one control tick,
                // so a frame of flat cells is sent flat. Channel 0's rise is >= 1 ms away.
                for (uint8_t i = 0; i < MS_N_ACT; i++) pulse_ticks[i] = pulse_next[i];
                pulse_new = 0;
            }
        } else {
            *port &= (uint8_t)~mask;
            isr_high = 0;
            isr_slot += SLOT_TICKS;
            if ((int16_t)(isr_slot - (uint16_t)(t + GUARD_TICKS)) < 0) isr_slot = t + GUARD_TICKS;
            if (++isr_ch == MS_N_ACT) {
                isr_ch = 0;
                frame_count++;
                if (frame_pending < 255) frame_pending++;
            }
            isr_next = isr_slot;
        }
        if ((int16_t)(isr_next - TCNT1) > MERGE_TICKS) break;
    }
    OCR1A = isr_next - EARLY_TICKS;
}

// ---------------------------------------------------------------- state
#define Q 256                                    // position fixed point: 0.1 mm / 256
#define STEP_Q ((int32_t)MS_SLEW_RATE * Q * (int32_t)(MS_FRAME_US / 1000) / 1000)
// The watchdog counts control ticks since the last valid frame; a frame arrives anywhere in a
// tick, so after k ticks the silence is in ((k-1), k] ticks. Tripping at WD_FRAMES + 1 ticks
// keeps the silence >= MS_WATCHDOG_MS (and < MS_WATCHDOG_MS + one tick).
#define WD_FRAMES ((uint16_t)((MS_WATCHDOG_MS * 1000UL + MS_FRAME_US - 1) / MS_FRAME_US))
// Encoded sizes of the replies (COBS adds one byte per 254, plus the delimiter).
#define WIRE_SIZE(payload) (MS_HEADER_SIZE + (payload) + MS_CRC_SIZE + 2)
static_assert(SERIAL_TX_BUFFER_SIZE == MS_LAW_SERIAL_TX_BUFFER && SERIAL_RX_BUFFER_SIZE == MS_LAW_SERIAL_RX_BUFFER,
              "build with the law layout's serial buffer sizes (SERIAL_FLAGS, hardware/build.py)");

static int32_t pos_q[MS_N_ACT];                  // slew-limited output position
static int16_t target[MS_N_ACT];                 // clamped command, 0.1 mm
static uint16_t clamped_low, clamped_high;
static uint16_t frames_ok, rejected[MS_N_REJECT], frames_lost, duplicates, wd_trips;
static uint16_t boot_id;                         // EEPROM boot counter: differs on every boot
static uint8_t flags = MS_FLAG_WATCHDOG;         // power-up: safe pose until the first frame
static uint8_t last_seq, have_seq;
static uint16_t last_crc;                        // CRC of the last accepted frame (duplicates)
static uint16_t frames_silent;
#define BOOT_ID_ADDR ((uint16_t *)0)

// Positions are never negative, so rounding to 0.1 mm is a shift (a 32-bit division costs
// ~40 us on the AVR, and status replies and pulse updates need ten of them).
static uint16_t tenths(int32_t q) { return (uint16_t)(((uint32_t)q + Q / 2) >> 8); }

static uint16_t ticks_for(int32_t q) {
#define SPAN_TICKS ((int32_t)(MS_PULSE_MAX_US - MS_PULSE_MIN_US) * TICKS_PER_US)
#if (MS_PULSE_MAX_US - MS_PULSE_MIN_US) * TICKS_PER_US == 2 * MS_STROKE
    return (uint16_t)(MS_PULSE_MIN_US * TICKS_PER_US + (((uint32_t)q + Q / 4) >> 7));
#else
    return (uint16_t)(MS_PULSE_MIN_US * TICKS_PER_US + (q * SPAN_TICKS / MS_STROKE + Q / 2) / Q);
#endif
}

static void publish_pulses() {
    uint16_t t[MS_N_ACT];
    for (uint8_t i = 0; i < MS_N_ACT; i++) t[i] = ticks_for(pos_q[i]);
    ATOMIC_BLOCK(ATOMIC_RESTORESTATE) {
        for (uint8_t i = 0; i < MS_N_ACT; i++) pulse_next[i] = t[i];
        pulse_new = 1;
    }
}

static int16_t clamp_height(int16_t h) {
    return h < 0 ? 0 : (h > MS_STROKE ? MS_STROKE : h);
}

// ---------------------------------------------------------------- transmit
#define MAX2(a, b) ((a) > (b) ? (a) : (b))
#define MAX_REPLY MAX2(MAX2(MS_SIZE_STATUS, MS_SIZE_LAW_OUTPUT), MAX2(MS_SIZE_PONG, MAX2(MS_SIZE_LAW_ACK, MS_SIZE_REJECT)))
// Replies are built in place (header, payload, CRC) and COBS-encoded on the way out.
static union {
    uint8_t raw[MS_HEADER_SIZE + MAX_REPLY + MS_CRC_SIZE];
    struct __attribute__((packed)) {
        uint8_t header[MS_HEADER_SIZE];
        union {
            ms_status_t status;
            ms_pong_t pong;
            ms_reject_t reject;
            ms_law_ack_t ack;
            ms_law_output_t out;
            uint8_t bytes[MAX_REPLY];
        } p;
    } f;
} tx;
#define TX_PAYLOAD (tx.f.p.bytes)
static_assert(MS_LAW_SERIAL_TX_BUFFER > WIRE_SIZE(MAX_REPLY), "the transmit buffer must hold every reply");

static void send_built(uint8_t type, uint8_t seq, uint8_t len) {
    uint8_t *body = tx.raw;
    body[0] = type;
    body[1] = seq;
    body[2] = len;
    uint16_t crc = MS_CRC_INIT;
    uint16_t n = MS_HEADER_SIZE + len;
    for (uint16_t i = 0; i < n; i++) crc = _crc_xmodem_update(crc, body[i]);
    body[n++] = crc & 0xFF;
    body[n++] = crc >> 8;
    // COBS: each block is a code byte (its length + 1) and up to 254 non-zero bytes; a zero
    // ends a block (and is dropped), a full block of 254 does not consume one.
    uint16_t i = 0;
    for (;;) {
        uint16_t j = i;
        while (j < n && body[j] && j - i < 254) j++;
        Serial.write((uint8_t)(j - i + 1));
        Serial.write(body + i, j - i);
        if (j - i == 254) {
            i = j;
            continue;
        }
        if (j >= n) break;
        i = j + 1;
    }
    Serial.write((uint8_t)0);
}

static void send_frame(uint8_t type, uint8_t seq, const void *payload, uint8_t len) {
    memcpy(TX_PAYLOAD, payload, len);
    send_built(type, seq, len);
}

static uint16_t ram_free_bytes();
static struct {
    uint8_t mode;                 // MS_MODE_*
    uint32_t ticks;               // evaluations since START_LAW
    uint32_t cycles, max_cycles;  // of the last / the longest evaluation
    uint16_t late, stale_ms;
} law_info;

static void send_status(uint8_t seq) {
    ms_status_t &s = tx.f.p.status;
    s.fw_major = MS_FW_MAJOR;
    s.fw_minor = MS_FW_MINOR;
    s.flags = flags;
    uint32_t frames;
    ATOMIC_BLOCK(ATOMIC_RESTORESTATE) { frames = frame_count; }
    s.time_ms = frames * (MS_FRAME_US / 1000);
    for (uint8_t i = 0; i < MS_N_ACT; i++) {
        s.target[i] = target[i];
        s.output[i] = tenths(pos_q[i]);
    }
    s.clamped_low = clamped_low;
    s.clamped_high = clamped_high;
    s.frames_ok = frames_ok;
    memcpy(s.rejected, rejected, sizeof(rejected));
    s.frames_lost = frames_lost;
    s.duplicates = duplicates;
    s.watchdog_trips = wd_trips;
    s.boot_id = boot_id;
    s.law_mode = law_info.mode;
    s.law_ticks = law_info.ticks;
    s.law_cycles = law_info.cycles;
    s.law_max_cycles = law_info.max_cycles;
    s.law_late = law_info.late;
    s.stale_ms = law_info.stale_ms;
    s.ram_free = ram_free_bytes();
    send_built(MS_MSG_STATUS, seq, sizeof(s));
}

static void reject(uint8_t reason, uint8_t seq, uint8_t detail) {
    ms_reject_t r;
    r.reason = reason;
    r.seq = seq;
    r.detail = detail;
    r.count = ++rejected[reason - 1];
    send_frame(MS_MSG_REJECT, seq, &r, sizeof(r));
}

// ---------------------------------------------------------------- receive
// One chunk as received; decoded in place, its payload read through the message structs.
static union {
    uint8_t raw[MS_MAX_ENCODED_TO_BOARD];
    struct __attribute__((packed)) {
        uint8_t header[MS_HEADER_SIZE];
        union {
            ms_start_law_t start;
            ms_positions_t positions;
            uint8_t bytes[MS_MAX_ENCODED_TO_BOARD - MS_HEADER_SIZE];
        } p;
    } f;
} rx;
#define rx_buf rx.raw
static uint8_t rx_len, rx_overflow;

// COBS decoding in place: the output never overtakes the input.
static int16_t cobs_decode(uint8_t *buf, uint8_t n) {
    uint8_t i = 0, o = 0;
    while (i < n) {
        uint8_t code = buf[i];
        if (code == 0 || (uint16_t)i + code > n) return -1;
        for (uint8_t k = 1; k < code; k++) buf[o++] = buf[i + k];
        i += code;
        if (code < 0xFF && i < n) buf[o++] = 0;
    }
    return o;
}

static uint8_t payload_size(uint8_t type) {
    switch (type) {
        case MS_MSG_PING: return MS_SIZE_PING;
        case MS_MSG_SET_HEIGHTS: return MS_SIZE_SET_HEIGHTS;
        case MS_MSG_LEVEL: return MS_SIZE_LEVEL;
        case MS_MSG_STOP: return MS_SIZE_STOP;
        case MS_MSG_GET_STATUS: return MS_SIZE_GET_STATUS;
        case MS_MSG_START_LAW: return MS_SIZE_START_LAW;
        case MS_MSG_POSITIONS: return MS_SIZE_POSITIONS;
        case MS_MSG_GET_LAW: return MS_SIZE_GET_LAW;
        case MS_MSG_STEP_LAW: return MS_SIZE_STEP_LAW;
        default: return 0xFF;
    }
}

static uint8_t reply_wire_size(uint8_t type) {
    switch (type) {
        case MS_MSG_PING: return WIRE_SIZE(MS_SIZE_PONG);
        case MS_MSG_START_LAW: case MS_MSG_POSITIONS: return WIRE_SIZE(MS_SIZE_LAW_ACK);
        case MS_MSG_GET_LAW: case MS_MSG_STEP_LAW: return WIRE_SIZE(MS_SIZE_LAW_OUTPUT);
        default: return WIRE_SIZE(MS_SIZE_STATUS);
    }
}

static uint16_t frame_crc;                       // CRC of the frame being handled

static void feed_watchdog() {
    frames_silent = 0;
    flags &= (uint8_t)~MS_FLAG_WATCHDOG;
}

static void accept(uint8_t seq) {
    frames_ok++;
    // seq numbers skipped since the last accepted frame: frames lost on the way
    if (have_seq) frames_lost += (uint8_t)(seq - last_seq - 1);
    last_seq = seq;
    last_crc = frame_crc;
    have_seq = 1;
    feed_watchdog();
}

static void send_pong(uint8_t seq, const uint8_t *nonce) {
    ms_pong_t r;
    memcpy(&r.nonce, nonce, 4);
    r.fw_major = MS_FW_MAJOR;
    r.fw_minor = MS_FW_MINOR;
    r.protocol = MS_PROTOCOL_VERSION;
    r.n_actuators = MS_N_ACT;
    r.spec_hash = MS_SPEC_HASH;
    r.boot_id = boot_id;
    r.law_hash = MS_LAW_HASH;
    r.law_nodes = MS_LAW_NODES;
    r.law_objects = MS_LAW_OBJECTS;
    r.law_block = MS_LAW_BLOCK;
    send_frame(MS_MSG_PONG, seq, &r, sizeof(r));
}

// ---------------------------------------------------------------- law mode
#define TICKS_PER_S 2000000UL                    // Timer1 at clk/8
#define DELIVERED_BYTES ((MS_LAW_OBJECTS + 7) / 8)
typedef struct {
    float x[MS_LAW_OBJECTS], y[MS_LAW_OBJECTS], vx[MS_LAW_OBJECTS], vy[MS_LAW_OBJECTS];
    uint8_t delivered[DELIVERED_BYTES];
    uint32_t t_ms;
    uint16_t age_ms;
} object_set_t;
static object_set_t objs;                        // the last complete set: what the law reads
static object_set_t stage;                       // the set being assembled from POSITIONS blocks
static uint8_t stage_next;                       // objects of `stage` received (0: none pending)
static uint8_t have_objs, objs_expired;          // a set arrived since START_LAW; it is older than level
static uint32_t objs_arrival;                    // when it was completed (ticks)
static law_state_t law;                          // its last command: the heights reported
#define LAW_Z(k) (law.last[MS_LAW_NODE_INDEX[k]])   // law node k of the last evaluation
static uint32_t law_z_tick = 0xFFFFFFFFUL, law_z_t_ms;
static uint8_t law_z_mode;
static uint32_t law_next;                        // next evaluation (ticks)
static uint8_t law_stepped;                      // STEPPED: evaluations on STEP_LAW, law time in periods
static uint32_t objs_arrival_tick;               // stepped: the evaluation count when the set arrived
static uint32_t law_period;                      // its period: whole ticks ...
static uint8_t law_period_q8, law_frac;          // ... and 1/256 tick
static volatile uint8_t *marker_port;
static uint8_t marker_mask;

static void law_off() { law_info.mode = MS_MODE_OFF; }
static void law_tick(uint32_t start);

static uint32_t next_law_us() {                  // to the next evaluation; 0: none scheduled
    if (law_info.mode == MS_MODE_OFF || law_stepped) return 0;
    const int32_t d = (int32_t)(law_next - now_ticks());
    return d > 0 ? (uint32_t)d / (TICKS_PER_S / 1000000UL) : 0;
}

static void send_law_ack(uint8_t seq) {
    ms_law_ack_t &a = tx.f.p.ack;
    a.mode = law_info.mode;
    a.ticks = law_info.ticks;
    a.blocks = stage_next;
    a.next_us = next_law_us();
    a.boot_id = boot_id;
    send_built(MS_MSG_LAW_ACK, seq, sizeof(a));
}

static void send_law_output(uint8_t seq) {
    ms_law_output_t &o = tx.f.p.out;
    o.tick = law_z_tick;
    o.t_ms = law_z_t_ms;
    o.mode = law_z_mode;
    o.boot_id = boot_id;
    o.next_us = next_law_us();
    for (uint8_t k = 0; k < MS_LAW_NODES; k++) o.z[k] = LAW_Z(k);
    send_built(MS_MSG_LAW_OUTPUT, seq, sizeof(o));
}

static uint8_t finite_f(float v) { return v == v && v - v == 0.0f; }

// START_LAW: the detail of a refusal, or -1 with the law configured (law_init leaves the
// running law as it was when it refuses).
static const float law_defaults[MS_N_LAW_PARAMS] PROGMEM = MS_LAW_DEFAULT_PARAMS;

static int16_t start_law(ms_start_law_t *m) {
    if (m->structure != MS_LAW_HASH) return MS_LAWREJ_STRUCTURE;
    if (m->flags & ~(MS_LAWFLAG_DEFAULTS | MS_LAWFLAG_STEPPED)) return MS_LAWREJ_FLAGS;
    if (m->flags & MS_LAWFLAG_DEFAULTS) {        // the compiled defaults, in place of the frame's
        memcpy_P(m->param, law_defaults, sizeof(m->param));
        m->law = MS_LAW_DEFAULT_LAW;
        m->Ir = MS_LAW_DEFAULT_IR;
        m->Jr = MS_LAW_DEFAULT_JR;
        m->exit_side = MS_LAW_DEFAULT_EXIT_SIDE;
        m->shape = MS_LAW_DEFAULT_SHAPE;
    }
    // the parameters are read in place (the AVR has no alignment rule; float is law_real)
    const int rc = law_init(&law, m->law, m->Ir, m->Jr, m->exit_side, m->shape, m->param);
    return rc >= 0 ? rc : -1;
}

static void handle_start_law(uint8_t seq, uint8_t stepped) {
    accept(seq);
    law_stepped = stepped;
    const float period = law.p[MS_P_period];
    const float ticks = period * (float)TICKS_PER_S;
    law_period = (uint32_t)ticks;
    law_period_q8 = (uint8_t)((ticks - (float)law_period) * 256.0f);
    law_frac = 0;
    law_next = now_ticks() + law_period;
    law_info.mode = MS_MODE_CONTROL;
    law_info.ticks = 0;
    law_info.cycles = law_info.max_cycles = 0;
    law_info.late = 0;
    law_info.stale_ms = 0;
    have_objs = objs_expired = 0;
    stage_next = 0;
    law_z_tick = 0xFFFFFFFFUL;
    law_z_t_ms = 0;
    law_z_mode = MS_MODE_CONTROL;
    send_law_ack(seq);
}

// POSITIONS: the detail of a refusal, or -1. A block continues the set being assembled (same
// t_ms, the next objects) or starts one (first = 0); every value must be finite.
static int16_t check_positions(const ms_positions_t *m) {
    if (m->count < 1 || m->count > MS_LAW_BLOCK || (uint16_t)m->first + m->count > MS_LAW_OBJECTS)
        return MS_LAWREJ_BLOCK;
    if (m->count != MS_LAW_BLOCK && m->first + m->count != MS_LAW_OBJECTS) return MS_LAWREJ_BLOCK;
    if (m->first != 0 && (m->first != stage_next || m->t_ms != stage.t_ms)) return MS_LAWREJ_BLOCK;
    for (uint8_t k = 0; k < m->count; k++)
        if (!finite_f(m->x[k]) || !finite_f(m->y[k]) || !finite_f(m->vx[k]) || !finite_f(m->vy[k]))
            return MS_LAWREJ_OBJECT_BASE + k;
    return -1;
}

static void handle_positions(uint8_t seq, const ms_positions_t *m) {
    accept(seq);
    if (m->first == 0) {
        stage.t_ms = m->t_ms;
        stage.age_ms = m->age_ms;
        memset(stage.delivered, 0, sizeof(stage.delivered));
    }
    for (uint8_t k = 0; k < m->count; k++) {
        const uint8_t i = m->first + k;
        stage.x[i] = m->x[k];
        stage.y[i] = m->y[k];
        stage.vx[i] = m->vx[k];
        stage.vy[i] = m->vy[k];
        if (m->delivered >> k & 1) stage.delivered[i >> 3] |= (uint8_t)(1u << (i & 7));
    }
    stage_next = m->first + m->count;
    if (stage_next == MS_LAW_OBJECTS) {         // complete: the law reads it from now on
        memcpy(&objs, &stage, sizeof(objs));
        objs_arrival = now_ticks();
        objs_arrival_tick = law_info.ticks;
        have_objs = 1;
        objs_expired = 0;
        stage_next = 0;
    }
    send_law_ack(seq);
}

// The first cell that would not be flat after clamping, or -1.
static int8_t first_non_flat(const ms_set_heights_t *m) {
    int16_t h[MS_N_ACT];
    for (uint8_t i = 0; i < MS_N_ACT; i++) h[i] = clamp_height(m->height[i]);
    for (uint8_t c = 0; c < MS_N_CELLS; c++) {
        const uint8_t *z = MS_CELL_CORNERS[c];
        int16_t d = h[z[0]] - h[z[1]] + h[z[2]] - h[z[3]];
        if (d > MS_FLAT_TOL || d < -MS_FLAT_TOL) return (int8_t)c;
    }
    return -1;
}

static void handle_set_heights(uint8_t seq, const ms_set_heights_t *m) {
    int16_t h[MS_N_ACT];
    uint16_t low = 0, high = 0;
    for (uint8_t i = 0; i < MS_N_ACT; i++) {
        int16_t v = m->height[i];
        if (v < 0) low |= 1u << i;
        if (v > MS_STROKE) high |= 1u << i;
        h[i] = clamp_height(v);
    }
    accept(seq);
    memcpy(target, h, sizeof(target));
    clamped_low = low;
    clamped_high = high;
    flags &= (uint8_t)~MS_FLAG_STOPPED;
    send_status(seq);
}

static void handle_chunk() {
    uint8_t *f = rx_buf;
    int16_t n = cobs_decode(rx_buf, rx_len);
    if (n < 0) return reject(MS_REJ_COBS, 0, 0xFF);
    if (n < MS_HEADER_SIZE + MS_CRC_SIZE || f[2] != n - MS_HEADER_SIZE - MS_CRC_SIZE)
        return reject(MS_REJ_LENGTH, n > 1 ? f[1] : 0, 0xFF);
    const uint8_t type = f[0], seq = f[1], len = f[2];
    uint16_t crc = MS_CRC_INIT;
    for (uint8_t i = 0; i < MS_HEADER_SIZE + len; i++) crc = _crc_xmodem_update(crc, f[i]);
    const uint8_t *c = f + MS_HEADER_SIZE + len;
    if (crc != (uint16_t)(c[0] | (uint16_t)c[1] << 8)) return reject(MS_REJ_CRC, seq, 0xFF);
    const uint8_t want = payload_size(type);
    if (want == 0xFF) return reject(MS_REJ_TYPE, seq, 0xFF);
    if (len != want) return reject(MS_REJ_PAYLOAD, seq, 0xFF);
    const uint8_t *p = f + MS_HEADER_SIZE;
    if (type == MS_MSG_SET_HEIGHTS) {
        ms_set_heights_t m;
        memcpy(&m, p, sizeof(m));
        const int8_t bad = first_non_flat(&m);
        if (bad >= 0) return reject(MS_REJ_NOT_FLAT, seq, (uint8_t)bad);
    }
    // Backpressure: a reply is sent whole or not at all, and the loop must not block on a full
    // transmit buffer while bytes keep arriving (the receive buffer would overflow and frames
    // vanish). A frame whose reply does not fit now is refused, unapplied: send it again.
    if (Serial.availableForWrite() < reply_wire_size(type)) return reject(MS_REJ_BUSY, seq, 0xFF);
    frame_crc = crc;
    if (have_seq && seq == last_seq && crc == last_crc) {
        // The same frame again (a retry whose first reply was lost or late): acknowledge it
        // with the current state, do not apply it twice.
        duplicates++;
        feed_watchdog();
        if (type == MS_MSG_PING) send_pong(seq, p);
        else if (type == MS_MSG_START_LAW || type == MS_MSG_POSITIONS) send_law_ack(seq);
        else if (type == MS_MSG_GET_LAW || type == MS_MSG_STEP_LAW) send_law_output(seq);
        else send_status(seq);
        return;
    }
    // Law frames are checked whole before anything changes (a refused one changes nothing).
    if (type == MS_MSG_START_LAW) {
        const int16_t bad = start_law(&rx.f.p.start);
        if (bad >= 0) return reject(MS_REJ_LAW, seq, (uint8_t)bad);
    }
    if (type == MS_MSG_POSITIONS) {
        const int16_t bad = check_positions(&rx.f.p.positions);
        if (bad >= 0) return reject(MS_REJ_LAW, seq, (uint8_t)bad);
    }
    if (type == MS_MSG_STEP_LAW && (law_info.mode == MS_MODE_OFF || !law_stepped))
        return reject(MS_REJ_LAW, seq, MS_LAWREJ_NOT_STEPPED);
    switch (type) {
        case MS_MSG_PING:
            accept(seq);
            send_pong(seq, p);
            break;
        case MS_MSG_SET_HEIGHTS: {
            ms_set_heights_t m;
            memcpy(&m, p, sizeof(m));
            law_off();
            handle_set_heights(seq, &m);
            break;
        }
        case MS_MSG_LEVEL: {
            ms_level_t m;
            memcpy(&m, p, sizeof(m));
            accept(seq);
            law_off();
            const int16_t h = clamp_height(m.height);
            for (uint8_t i = 0; i < MS_N_ACT; i++) target[i] = h;
            clamped_low = m.height < 0 ? (1u << MS_N_ACT) - 1 : 0;
            clamped_high = m.height > MS_STROKE ? (1u << MS_N_ACT) - 1 : 0;
            flags &= (uint8_t)~MS_FLAG_STOPPED;
            send_status(seq);
            break;
        }
        case MS_MSG_STOP:
            accept(seq);
            law_off();
            for (uint8_t i = 0; i < MS_N_ACT; i++) {
                target[i] = (int16_t)tenths(pos_q[i]);
                pos_q[i] = (int32_t)target[i] * Q;
            }
            publish_pulses();
            flags = (flags | MS_FLAG_STOPPED) & (uint8_t)~MS_FLAG_MOVING;
            send_status(seq);
            break;
        case MS_MSG_GET_STATUS:
            accept(seq);
            send_status(seq);
            break;
        case MS_MSG_START_LAW:
            handle_start_law(seq, (rx.f.p.start.flags & MS_LAWFLAG_STEPPED) != 0);
            break;
        case MS_MSG_POSITIONS:
            handle_positions(seq, &rx.f.p.positions);
            break;
        case MS_MSG_GET_LAW:
            accept(seq);
            send_law_output(seq);
            break;
        case MS_MSG_STEP_LAW:
            accept(seq);
            law_tick(now_ticks());
            send_law_output(seq);
            break;
    }
}

static void rx_byte(uint8_t b) {
    if (b != 0) {
        if (rx_len < sizeof(rx_buf)) rx_buf[rx_len++] = b;
        else rx_overflow = 1;
        return;
    }
    if (rx_overflow) reject(MS_REJ_OVERFLOW, 0, 0xFF);
    else if (rx_len) handle_chunk();
    rx_len = 0;
    rx_overflow = 0;
}

// ---------------------------------------------------------------- control tick (every frame)
static void control_tick() {
    if (frames_silent < 0xFFFF) frames_silent++;
    if (frames_silent > WD_FRAMES && !(flags & MS_FLAG_WATCHDOG)) {
        for (uint8_t i = 0; i < MS_N_ACT; i++) target[i] = MS_SAFE_HEIGHT;
        flags = (flags | MS_FLAG_WATCHDOG) & (uint8_t)~MS_FLAG_STOPPED;
        wd_trips++;
        law_off();                               // link lost: the law stops; START_LAW again
    }
    // Move all actuators along the straight line to the target, the farthest at the slew
    // rate: a convex combination of two flat poses is flat, so cells stay flat on the way.
    int32_t d[MS_N_ACT], dmax = 0;
    for (uint8_t i = 0; i < MS_N_ACT; i++) {
        d[i] = (int32_t)target[i] * Q - pos_q[i];
        int32_t a = d[i] < 0 ? -d[i] : d[i];
        if (a > dmax) dmax = a;
    }
    if (dmax == 0) {
        flags &= (uint8_t)~MS_FLAG_MOVING;
        return;
    }
    flags |= MS_FLAG_MOVING;
    for (uint8_t i = 0; i < MS_N_ACT; i++)
        pos_q[i] = dmax <= STEP_Q ? (int32_t)target[i] * Q : pos_q[i] + d[i] * STEP_Q / dmax;
    publish_pulses();
}

// ---------------------------------------------------------------- law tick (its own period)
// The law's command to the actuators (prototype layout): quantised to 0.1 mm, clamped, applied
// only if every cell is flat (as a SET_HEIGHTS would be); a non-flat one counts as NOT_FLAT.
static void drive(uint8_t hold_here) {
#if MS_LAW_DRIVES_CHANNELS
    if (hold_here) {                             // held where the actuators are (as STOP)
        for (uint8_t i = 0; i < MS_N_ACT; i++) target[i] = (int16_t)tenths(pos_q[i]);
        return;
    }
    ms_set_heights_t m;
    for (uint8_t i = 0; i < MS_N_ACT; i++) {
        float v = floorf(LAW_Z(MS_LAW_CHANNEL_NODE[i]) * (float)(10.0 * MS_LAW_MM_PER_UNIT) + 0.5f);
        m.height[i] = v < -32768.0f ? -32768 : (v > 32767.0f ? 32767 : (int16_t)v);
    }
    if (first_non_flat(&m) >= 0) {
        rejected[MS_REJ_NOT_FLAT - 1]++;
        return;
    }
    uint16_t low = 0, high = 0;
    for (uint8_t i = 0; i < MS_N_ACT; i++) {
        if (m.height[i] < 0) low |= 1u << i;
        if (m.height[i] > MS_STROKE) high |= 1u << i;
        target[i] = clamp_height(m.height[i]);
    }
    clamped_low = low;
    clamped_high = high;
    flags &= (uint8_t)~MS_FLAG_STOPPED;
#else
    (void)hold_here;
#endif
}

static void law_tick(uint32_t start) {
    *marker_port |= marker_mask;
    // Age of the positions: at sending (age_ms) plus since they arrived here (stepped: in law
    // periods since the evaluation count at their arrival).
    uint32_t stale = 0xFFFFFFFFUL;
    if (have_objs && !objs_expired) {
        if (law_stepped)
            stale = objs.age_ms + (uint32_t)((float)(law_info.ticks - objs_arrival_tick) * law.p[MS_P_period] * 1000.0f);
        else
            stale = objs.age_ms + (start - objs_arrival) / (TICKS_PER_S / 1000);
        if (stale > MS_LAW_LEVEL_AFTER_MS) objs_expired = 1;   // no wrap-around after 35 min
    }
    law_info.stale_ms = stale > 0xFFFF ? 0xFFFF : (uint16_t)stale;
    const uint8_t before = law_info.mode;
    if (stale > MS_LAW_LEVEL_AFTER_MS) {
        law_info.mode = MS_MODE_LEVEL;
        law_fixed(&law, LAW_FIX_LEVEL, 0.5f * law.p[MS_P_stroke], 0);
        drive(0);
    } else if (stale > MS_LAW_HOLD_AFTER_MS) {
        law_info.mode = MS_MODE_HOLD;
        law_fixed(&law, before == MS_MODE_HOLD ? LAW_FIX_KEEP : LAW_FIX_HERE, 0.0f, 0);
        if (before != MS_MODE_HOLD) drive(1);
    } else {
        law_info.mode = MS_MODE_CONTROL;
        uint8_t active[MS_LAW_OBJECTS];
        for (uint8_t k = 0; k < MS_LAW_OBJECTS; k++) active[k] = !(objs.delivered[k >> 3] >> (k & 7) & 1);
        law_step(&law, objs.x, objs.y, objs.vx, objs.vy, active, 0);
        drive(0);
    }
    law_z_tick = law_info.ticks++;
    law_z_t_ms = objs.t_ms;
    law_z_mode = law_info.mode;
    const uint32_t cycles = (now_ticks() - start) * (F_CPU / TICKS_PER_S);
    law_info.cycles = cycles;
    if (cycles > law_info.max_cycles) law_info.max_cycles = cycles;
    *marker_port &= (uint8_t)~marker_mask;
}

static void law_advance() {                      // the next evaluation instant
    law_next += law_period;
    const uint16_t f = (uint16_t)law_frac + law_period_q8;
    law_next += f >> 8;
    law_frac = (uint8_t)f;
}

// Run the law when due. A late evaluation runs once; periods already missed are skipped and
// counted (no burst of catch-up evaluations), so the schedule keeps its phase.
static void law_poll() {
    if (law_info.mode == MS_MODE_OFF || law_stepped) return;
    const uint32_t now = now_ticks();
    if ((int32_t)(now - law_next) < 0) return;
    law_tick(now);
    law_advance();
    const uint32_t after = now_ticks();
    while ((int32_t)(after - law_next) >= 0) {
        law_advance();
        if (law_info.late < 0xFFFF) law_info.late++;
    }
}

// ---------------------------------------------------------------- RAM high water
// Stack painting: before main, every byte from the end of .bss to the top of RAM is set to a
// pattern; the bytes still holding it were never written (stack or heap).
#define PAINT 0xC5
extern uint8_t _end;
extern uint8_t __stack;
extern "C" void paint_ram(void) __attribute__((naked, used, section(".init3")));
void paint_ram(void) {
    __asm volatile(
        "    ldi r30, lo8(_end)\n"
        "    ldi r31, hi8(_end)\n"
        "    ldi r24, %0\n"
        "    ldi r25, hi8(__stack)\n"
        "    rjmp 2f\n"
        "1:  st Z+, r24\n"
        "2:  cpi r30, lo8(__stack)\n"
        "    cpc r31, r25\n"
        "    brlo 1b\n"
        "    breq 1b\n" ::"i"(PAINT));
}

static uint16_t ram_free_bytes() {
    const uint8_t *p = &_end;
    uint16_t n = 0;
    while (p <= &__stack && *p == PAINT) {
        p++;
        n++;
    }
    return n;
}

// ---------------------------------------------------------------- Arduino entry points
void setup() {
    TIMSK0 = 0;  // no millis(): Timer0's interrupt would only add jitter
    // A new identifier on every boot, so the PC can tell a board that reset behind the port
    // (erased EEPROM reads 0xFFFF: the first boot is 0). update only writes a changed cell.
    boot_id = eeprom_read_word(BOOT_ID_ADDR) + 1;
    eeprom_update_word(BOOT_ID_ADDR, boot_id);
    for (uint8_t i = 0; i < MS_N_ACT; i++) {
        pinMode(MS_PINS[i], OUTPUT);
        digitalWrite(MS_PINS[i], LOW);
        pin_port[i] = portOutputRegister(digitalPinToPort(MS_PINS[i]));
        pin_mask[i] = digitalPinToBitMask(MS_PINS[i]);
        target[i] = MS_SAFE_HEIGHT;
        pos_q[i] = (int32_t)MS_SAFE_HEIGHT * Q;
    }
    publish_pulses();
    for (uint8_t i = 0; i < MS_N_ACT; i++) pulse_ticks[i] = pulse_next[i];
    pinMode(MS_MARKER_PIN, OUTPUT);
    digitalWrite(MS_MARKER_PIN, LOW);
    marker_port = portOutputRegister(digitalPinToPort(MS_MARKER_PIN));
    marker_mask = digitalPinToBitMask(MS_MARKER_PIN);
    Serial.begin(MS_BAUDRATE);
    set_sleep_mode(SLEEP_MODE_IDLE);
    cli();
    TCCR1A = 0;
    TCCR1B = _BV(CS11);  // normal mode, clk/8
    time_base16 = TCNT1;
    isr_slot = TCNT1 + 1000;
    isr_next = isr_slot;
    OCR1A = isr_next - EARLY_TICKS;
    TIFR1 = _BV(OCF1A);
    TIMSK1 = _BV(OCIE1A);
    sei();
}

// Sleep (idle: timers and UART run) until the next interrupt when there is nothing to do. The
// pulse generator interrupts at least every 2 ms, so a law evaluation starts at most 2 ms
// after its instant (a compare-B alarm would start it on time, but writing OCR1B upsets
// simavr's Timer1).
static void idle() {
    cli();
    uint8_t sleep = !Serial.available() && !frame_pending;
    if (sleep && law_info.mode != MS_MODE_OFF && !law_stepped && (int32_t)(law_next - now_ticks()) <= 0)
        sleep = 0;
    if (sleep) {
        sleep_enable();
        sei();                                   // the instruction after sei runs first: no lost wake-up
        sleep_cpu();
        sleep_disable();
    }
    sei();
}

void loop() {
    while (Serial.available() > 0) rx_byte((uint8_t)Serial.read());
    while (frame_pending) {
        ATOMIC_BLOCK(ATOMIC_RESTORESTATE) { frame_pending--; }
        control_tick();
    }
    law_poll();
    idle();
}
