// morphsurf prototype firmware (Arduino Uno, ATmega328P @ 16 MHz).
// Drives the ten Firgelli L12-I position inputs with a Timer1 pulse generator, parses the
// COBS/CRC-16 protocol of hardware/protocol_spec.toml (layout in the generated protocol_gen.h)
// and enforces the safety rules whatever the PC sends: clamp to the stroke, slew limit,
// flatness check, and a link watchdog that levels the surface. The link rules: a repeated
// frame (same seq and CRC as the last accepted one) is acknowledged, not applied again; a frame
// whose reply does not fit the transmit buffer is refused with BUSY (never dropped); every boot
// has its own identifier (an EEPROM counter) in PONG and STATUS.
#include <avr/eeprom.h>
#include <util/crc16.h>
#include <util/atomic.h>
#include <string.h>
#include "protocol_gen.h"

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
static volatile uint8_t frame_flag;
static volatile uint32_t frame_count;
static uint8_t isr_ch, isr_high;
static uint16_t isr_next, isr_slot;

ISR(TIMER1_COMPA_vect) {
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
                frame_flag = 1;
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
static_assert(SERIAL_TX_BUFFER_SIZE == MS_SERIAL_TX_BUFFER && SERIAL_RX_BUFFER_SIZE == MS_SERIAL_RX_BUFFER,
              "build with the spec's serial buffer sizes (SERIAL_FLAGS in the Makefile)");
static_assert(MS_SERIAL_TX_BUFFER > WIRE_SIZE(MS_SIZE_STATUS), "the transmit buffer must hold a STATUS reply");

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
static void send_frame(uint8_t type, uint8_t seq, const void *payload, uint8_t len) {
    uint8_t body[MS_HEADER_SIZE + MS_SIZE_STATUS + MS_CRC_SIZE];
    uint8_t out[sizeof(body) + sizeof(body) / 254 + 2];
    body[0] = type;
    body[1] = seq;
    body[2] = len;
    memcpy(body + MS_HEADER_SIZE, payload, len);
    uint16_t crc = MS_CRC_INIT;
    uint8_t n = MS_HEADER_SIZE + len;
    for (uint8_t i = 0; i < n; i++) crc = _crc_xmodem_update(crc, body[i]);
    body[n++] = crc & 0xFF;
    body[n++] = crc >> 8;
    // COBS encode
    uint8_t code_pos = 0, code = 1, o = 1;
    for (uint8_t i = 0; i < n; i++) {
        if (body[i]) {
            out[o++] = body[i];
            code++;
        }
        if (!body[i] || code == 0xFF) {
            out[code_pos] = code;
            code_pos = o++;
            code = 1;
        }
    }
    out[code_pos] = code;
    out[o++] = 0;
    Serial.write(out, o);
}

static void send_status(uint8_t seq) {
    ms_status_t s;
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
    send_frame(MS_MSG_STATUS, seq, &s, sizeof(s));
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
static uint8_t rx_buf[MS_MAX_ENCODED_TO_BOARD];
static uint8_t rx_len, rx_overflow;

static int16_t cobs_decode(const uint8_t *in, uint8_t n, uint8_t *out) {
    uint8_t i = 0, o = 0;
    while (i < n) {
        uint8_t code = in[i];
        if (code == 0 || (uint16_t)i + code > n) return -1;
        for (uint8_t k = 1; k < code; k++) out[o++] = in[i + k];
        i += code;
        if (code < 0xFF && i < n) out[o++] = 0;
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
        default: return 0xFF;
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
    send_frame(MS_MSG_PONG, seq, &r, sizeof(r));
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
    uint8_t f[MS_MAX_ENCODED_TO_BOARD];
    int16_t n = cobs_decode(rx_buf, rx_len, f);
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
    const uint8_t reply = type == MS_MSG_PING ? WIRE_SIZE(MS_SIZE_PONG) : WIRE_SIZE(MS_SIZE_STATUS);
    if (Serial.availableForWrite() < reply) return reject(MS_REJ_BUSY, seq, 0xFF);
    frame_crc = crc;
    if (have_seq && seq == last_seq && crc == last_crc) {
        // The same frame again (a retry whose first reply was lost or late): acknowledge it
        // with the current state, do not apply it twice.
        duplicates++;
        feed_watchdog();
        if (type == MS_MSG_PING) send_pong(seq, p);
        else send_status(seq);
        return;
    }
    switch (type) {
        case MS_MSG_PING:
            accept(seq);
            send_pong(seq, p);
            break;
        case MS_MSG_SET_HEIGHTS: {
            ms_set_heights_t m;
            memcpy(&m, p, sizeof(m));
            handle_set_heights(seq, &m);
            break;
        }
        case MS_MSG_LEVEL: {
            ms_level_t m;
            memcpy(&m, p, sizeof(m));
            accept(seq);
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
    Serial.begin(MS_BAUDRATE);
    cli();
    TCCR1A = 0;
    TCCR1B = _BV(CS11);  // normal mode, clk/8
    isr_slot = TCNT1 + 1000;
    isr_next = isr_slot;
    OCR1A = isr_next - EARLY_TICKS;
    TIFR1 = _BV(OCF1A);
    TIMSK1 = _BV(OCIE1A);
    sei();
}

void loop() {
    while (Serial.available() > 0) rx_byte((uint8_t)Serial.read());
    if (frame_flag) {
        frame_flag = 0;
        control_tick();
    }
}
