/* labctl Bluetooth serial robot protocol, version 2: codec and robot rules (see labctl_proto.h, ../PROTOCOL.md). */
#include "labctl_proto.h"

#include <string.h>

static void put_u16(uint8_t *p, uint16_t v) {
    p[0] = (uint8_t)(v & 0xFFu);
    p[1] = (uint8_t)(v >> 8);
}

static void put_u32(uint8_t *p, uint32_t v) {
    p[0] = (uint8_t)(v & 0xFFu);
    p[1] = (uint8_t)((v >> 8) & 0xFFu);
    p[2] = (uint8_t)((v >> 16) & 0xFFu);
    p[3] = (uint8_t)(v >> 24);
}

static uint16_t get_u16(const uint8_t *p) { return (uint16_t)(p[0] | ((uint16_t)p[1] << 8)); }

static uint32_t get_u32(const uint8_t *p) {
    return (uint32_t)p[0] | ((uint32_t)p[1] << 8) | ((uint32_t)p[2] << 16) | ((uint32_t)p[3] << 24);
}

static void put_f32(uint8_t *p, float f) {
    uint32_t bits;
    memcpy(&bits, &f, sizeof bits);
    put_u32(p, bits);
}

static float get_f32(const uint8_t *p) {
    uint32_t bits = get_u32(p);
    float f;
    memcpy(&f, &bits, sizeof f);
    return f;
}

uint16_t lp_crc16(const uint8_t *data, size_t n) {
    uint16_t crc = 0xFFFFu;
    size_t i;
    int bit;
    for (i = 0; i < n; ++i) {
        crc ^= (uint16_t)((uint16_t)data[i] << 8);
        for (bit = 0; bit < 8; ++bit) {
            crc = (crc & 0x8000u) ? (uint16_t)((crc << 1) ^ 0x1021u) : (uint16_t)(crc << 1);
        }
    }
    return crc;
}

size_t lp_cobs_encode(const uint8_t *in, size_t n, uint8_t *out) {
    size_t code_at = 0, o = 1, i;
    uint8_t code = 1;
    for (i = 0; i < n; ++i) {
        if (in[i] == 0) {
            out[code_at] = code;
            code_at = o++;
            code = 1;
        } else {
            out[o++] = in[i];
            if (++code == 0xFFu) {
                out[code_at] = code;
                if (i + 1 == n) {
                    return o; /* a full block ends the data: no trailing code byte */
                }
                code_at = o++;
                code = 1;
            }
        }
    }
    out[code_at] = code;
    return o;
}

int lp_cobs_decode(const uint8_t *in, size_t n, uint8_t *out, size_t cap) {
    size_t i = 0, o = 0, end, j;
    while (i < n) {
        uint8_t code = in[i];
        end = i + code;
        if (code == 0 || end > n) {
            return -1;
        }
        for (j = i + 1; j < end; ++j) {
            if (in[j] == 0 || o >= cap) {
                return -1;
            }
            out[o++] = in[j];
        }
        if (code < 0xFFu && end < n) {
            if (o >= cap) {
                return -1;
            }
            out[o++] = 0;
        }
        i = end;
    }
    return (int)o;
}

size_t lp_encode_frame(uint8_t type, uint8_t robot_id, uint32_t seq, uint32_t time_us, uint32_t epoch,
                       const uint8_t *payload, uint8_t length, uint8_t *out, size_t cap) {
    uint8_t raw[LP_MAX_FRAME];
    size_t n, encoded;
    if (length > LP_MAX_PAYLOAD || cap < LP_MAX_WIRE) {
        return 0;
    }
    raw[0] = LP_VERSION;
    raw[1] = type;
    raw[2] = robot_id;
    put_u32(raw + 3, seq);
    put_u32(raw + 7, time_us);
    put_u32(raw + 11, epoch);
    raw[15] = length;
    if (length > 0) {
        memcpy(raw + LP_HEADER_SIZE, payload, length);
    }
    n = LP_HEADER_SIZE + length;
    put_u16(raw + n, lp_crc16(raw, n));
    n += LP_CRC_SIZE;
    encoded = lp_cobs_encode(raw, n, out);
    out[encoded] = 0;
    return encoded + 1;
}

size_t lp_make_command(uint8_t robot_id, uint32_t seq, uint32_t time_us, uint32_t epoch,
                       float wheel_left, float wheel_right, uint8_t *out, size_t cap) {
    uint8_t p[LP_COMMAND_PAYLOAD];
    put_f32(p, wheel_left);
    put_f32(p + 4, wheel_right);
    return lp_encode_frame(LP_COMMAND, robot_id, seq, time_us, epoch, p, LP_COMMAND_PAYLOAD, out, cap);
}

size_t lp_make_empty(uint8_t type, uint8_t robot_id, uint32_t seq, uint32_t time_us, uint32_t epoch,
                     uint8_t *out, size_t cap) {
    return lp_encode_frame(type, robot_id, seq, time_us, epoch, NULL, 0, out, cap);
}

size_t lp_make_resume(uint8_t robot_id, uint32_t seq, uint32_t time_us, uint32_t epoch,
                      uint32_t challenge, uint8_t *out, size_t cap) {
    uint8_t p[LP_RESUME_PAYLOAD];
    put_u32(p, challenge);
    return lp_encode_frame(LP_RESUME, robot_id, seq, time_us, epoch, p, LP_RESUME_PAYLOAD, out, cap);
}

size_t lp_make_status(uint8_t robot_id, uint32_t seq, uint32_t time_us, uint32_t epoch,
                      const lp_status *s, uint8_t *out, size_t cap) {
    uint8_t p[LP_STATUS_PAYLOAD];
    put_u32(p, s->seq_ack);
    put_u32(p + 4, s->ack_age_us);
    put_u16(p + 8, s->rx_count);
    put_u16(p + 10, s->rx_dropped);
    put_u32(p + 12, (uint32_t)s->encoder_left);
    put_u32(p + 16, (uint32_t)s->encoder_right);
    put_u16(p + 20, s->battery_mv);
    p[22] = s->flags;
    put_u32(p + 23, s->challenge);
    return lp_encode_frame(LP_STATUS, robot_id, seq, time_us, epoch, p, LP_STATUS_PAYLOAD, out, cap);
}

static int payload_size(uint8_t type) {
    switch (type) {
    case LP_COMMAND:
        return (int)LP_COMMAND_PAYLOAD;
    case LP_HEARTBEAT:
    case LP_STOP:
        return 0;
    case LP_RESUME:
        return (int)LP_RESUME_PAYLOAD;
    case LP_STATUS:
        return (int)LP_STATUS_PAYLOAD;
    default:
        return -1;
    }
}

int lp_unpack_frame(const uint8_t *raw, size_t n, lp_frame *f) {
    int expected;
    if (n < LP_MIN_FRAME) {
        return LP_ERR_SHORT;
    }
    if (lp_crc16(raw, n - LP_CRC_SIZE) != get_u16(raw + n - LP_CRC_SIZE)) {
        return LP_ERR_CRC;
    }
    if (raw[0] != LP_VERSION) {
        return LP_ERR_VERSION;
    }
    if (raw[15] > LP_MAX_PAYLOAD) {
        return LP_ERR_OVERSIZED;
    }
    if ((size_t)raw[15] != n - LP_MIN_FRAME) {
        return LP_ERR_LENGTH;
    }
    expected = payload_size(raw[1]);
    if (expected < 0) {
        return LP_ERR_TYPE;
    }
    if (raw[15] != (uint8_t)expected) {
        return LP_ERR_LENGTH;
    }
    f->version = raw[0];
    f->type = raw[1];
    f->robot_id = raw[2];
    f->seq = get_u32(raw + 3);
    f->time_us = get_u32(raw + 7);
    f->epoch = get_u32(raw + 11);
    f->length = raw[15];
    memcpy(f->payload, raw + LP_HEADER_SIZE, f->length);
    return -1;
}

void lp_decoder_init(lp_decoder *d) { memset(d, 0, sizeof *d); }

int lp_decoder_feed(lp_decoder *d, uint8_t byte, lp_frame *frame) {
    uint8_t raw[LP_MAX_ENCODED];
    int n, cause;
    if (byte != 0) {
        if (d->overrun) {
            return 0;
        }
        if (d->len >= LP_MAX_ENCODED) {
            d->overrun = 1;
            d->len = 0;
            d->errors[LP_ERR_OVERRUN]++;
            return 0;
        }
        d->buf[d->len++] = byte;
        return 0;
    }
    d->overrun = 0;
    if (d->len == 0) {
        return 0;
    }
    n = lp_cobs_decode(d->buf, d->len, raw, sizeof raw);
    d->len = 0;
    if (n < 0) {
        d->errors[LP_ERR_COBS]++;
        return 0;
    }
    cause = lp_unpack_frame(raw, (size_t)n, frame);
    if (cause >= 0) {
        d->errors[cause]++;
        return 0;
    }
    d->frames++;
    return 1;
}

uint32_t lp_decoder_dropped(const lp_decoder *d) {
    uint32_t total = 0;
    int i;
    for (i = 0; i < LP_ERR_COUNT; ++i) {
        total += d->errors[i];
    }
    return total;
}

void lp_parse_command(const lp_frame *f, float *wheel_left, float *wheel_right) {
    *wheel_left = get_f32(f->payload);
    *wheel_right = get_f32(f->payload + 4);
}

uint32_t lp_parse_resume(const lp_frame *f) { return get_u32(f->payload); }

void lp_parse_status(const lp_frame *f, lp_status *s) {
    const uint8_t *p = f->payload;
    s->seq_ack = get_u32(p);
    s->ack_age_us = get_u32(p + 4);
    s->rx_count = get_u16(p + 8);
    s->rx_dropped = get_u16(p + 10);
    s->encoder_left = (int32_t)get_u32(p + 12);
    s->encoder_right = (int32_t)get_u32(p + 16);
    s->battery_mv = get_u16(p + 20);
    s->flags = p[22];
    s->challenge = get_u32(p + 23);
}

int lp_seq_newer(uint32_t seq, uint32_t last) {
    uint32_t d = (uint32_t)(seq - last);
    return d != 0u && d < 0x80000000u;
}

/* ---- robot rules ------------------------------------------------------------------------ */

void lp_clock_reset(lp_clock *c) { memset(c, 0, sizeof *c); }

static int32_t as_s32(uint32_t x) {
    return x & 0x80000000u ? -(int32_t)(~x) - 1 : (int32_t)x;
}

int32_t lp_clock_observe(lp_clock *c, uint32_t host_time_us, uint32_t rx_us) {
    uint32_t offset = rx_us - host_time_us, elapsed;
    int32_t late;
    if (!c->have) {
        c->have = 1;
        c->offset_min = offset;
        c->last_rx_us = rx_us;
        return 0;
    }
    elapsed = rx_us - c->last_rx_us;
    c->last_rx_us = rx_us;
    if (elapsed < 0x80000000u) {
        c->offset_min += (elapsed < LP_LEAK_CAP_US ? elapsed : LP_LEAK_CAP_US) >> LP_LEAK_SHIFT;
    }
    late = as_s32(offset - c->offset_min);
    if (late < 0) {
        c->offset_min = offset;
        return 0;
    }
    return late;
}

void lp_session_init(lp_session *s, uint8_t robot_id, float wheel_limit, uint32_t challenge) {
    memset(s, 0, sizeof *s);
    s->robot_id = robot_id;
    s->wheel_limit = wheel_limit;
    s->challenge = challenge;
    s->latched = 1;
}

static int32_t accept_frame(lp_session *s, const lp_frame *f, uint32_t rx_us) {
    s->window = s->seq_ack = f->seq;
    s->rx_count++;
    return lp_clock_observe(&s->clock, f->time_us, rx_us);
}

static int drop(lp_session *s, int cause, int *out_cause) {
    s->dropped[cause]++;
    *out_cause = cause;
    return LP_A_DROP;
}

int lp_session_handle(lp_session *s, const lp_frame *f, uint32_t rx_us, uint32_t random_u32,
                      int *cause, int *answer) {
    int32_t late;
    float left, right;
    *cause = -1;
    *answer = 0;
    if (f->robot_id != s->robot_id) {
        if (f->robot_id == LP_BROADCAST_ID && f->type == LP_STOP) {
            s->latched = 1;
            s->left = s->right = 0.0f;
            return LP_A_STOP;
        }
        return drop(s, LP_R_ROBOT_ID, cause);
    }
    if (f->type == LP_STATUS) {
        return drop(s, LP_R_UNEXPECTED, cause);
    }
    if (f->type == LP_STOP) {
        s->latched = 1;
        s->left = s->right = 0.0f;
        if (f->epoch != 0u && f->epoch != s->epoch) { /* a new session */
            s->epoch = f->epoch;
            s->challenge = random_u32;
            lp_clock_reset(&s->clock);
            (void)accept_frame(s, f, rx_us);
            *answer = 1;
            return LP_A_STOP;
        }
        if (s->epoch != 0u && f->epoch == s->epoch && lp_seq_newer(f->seq, s->window)) {
            (void)accept_frame(s, f, rx_us);
        }
        return LP_A_STOP;
    }
    if (s->epoch == 0u || f->epoch != s->epoch) {
        return drop(s, LP_R_EPOCH, cause);
    }
    if (!lp_seq_newer(f->seq, s->window)) {
        return drop(s, LP_R_STALE, cause);
    }
    late = accept_frame(s, f, rx_us);
    if (f->type == LP_HEARTBEAT) {
        *answer = 1;
        return LP_A_STATUS;
    }
    if (late > (int32_t)LP_WATCHDOG_US) {
        return drop(s, LP_R_LATE, cause);
    }
    if (f->type == LP_RESUME) {
        *answer = 1;
        if (lp_parse_resume(f) != s->challenge) {
            return drop(s, LP_R_CHALLENGE, cause);
        }
        s->latched = 0;
        s->challenge = random_u32; /* a RESUME is good once */
        return LP_A_RESUME;
    }
    if (s->latched) {
        return drop(s, LP_R_LATCHED, cause);
    }
    lp_parse_command(f, &left, &right);
    if (!(left == left) || !(right == right) || left > s->wheel_limit || left < -s->wheel_limit ||
        right > s->wheel_limit || right < -s->wheel_limit) {
        s->dropped[LP_R_REJECTED]++;
        *cause = LP_R_REJECTED;
        s->left = s->right = 0.0f;
        return LP_A_REJECT;
    }
    s->left = left;
    s->right = right;
    return LP_A_DRIVE;
}
