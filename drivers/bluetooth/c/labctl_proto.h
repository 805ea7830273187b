/*
 * labctl Bluetooth serial robot protocol, version 2 (see ../PROTOCOL.md): portable C99 codec.
 *
 * No malloc, no I/O, no globals: builders write one framed message (COBS-stuffed,
 * 0x00-terminated) into a caller's buffer; lp_decoder_feed() takes one received byte at a
 * time and reports a frame when one completes, counting what it drops by cause;
 * lp_session_handle() applies the robot's acceptance rules (session epoch, challenge,
 * sequence window, freshness) to each frame.
 * The Python twins are ../codec.py and ../session.py; the host test checks them byte for
 * byte and decision for decision.
 */
#ifndef LABCTL_PROTO_H
#define LABCTL_PROTO_H

#include <stddef.h>
#include <stdint.h>

#ifdef __cplusplus
extern "C" {
#endif

#define LP_VERSION 2u
#define LP_BROADCAST_ID 255u
#define LP_HEADER_SIZE 16u
#define LP_CRC_SIZE 2u
#define LP_MAX_PAYLOAD 32u
#define LP_MIN_FRAME (LP_HEADER_SIZE + LP_CRC_SIZE)                 /* 18 */
#define LP_MAX_FRAME (LP_HEADER_SIZE + LP_MAX_PAYLOAD + LP_CRC_SIZE) /* 50 */
#define LP_MAX_ENCODED (LP_MAX_FRAME + 1u)                          /* 51, without delimiter */
#define LP_MAX_WIRE (LP_MAX_ENCODED + 1u)                           /* 52, with delimiter */
#define LP_WATCHDOG_MS 200u
#define LP_WATCHDOG_US (LP_WATCHDOG_MS * 1000u)
#define LP_LEAK_CAP_US 1000000u /* freshness clock: drift allowance per frame capped at this span */
#define LP_LEAK_SHIFT 10        /* drift allowance 1/1024 of the robot time between frames */
#define LP_STATUS_PERIOD_MS 50u

#define LP_COMMAND_PAYLOAD 8u
#define LP_RESUME_PAYLOAD 4u
#define LP_STATUS_PAYLOAD 27u

enum lp_type {
    LP_COMMAND = 0x01,
    LP_HEARTBEAT = 0x02,
    LP_STOP = 0x03,
    LP_RESUME = 0x04,
    LP_STATUS = 0x81
};

enum lp_flag {
    LP_FLAG_LATCHED_STOP = 0x01,
    LP_FLAG_WATCHDOG_STOP = 0x02,
    LP_FLAG_LOW_BATTERY = 0x04,
    LP_FLAG_REJECTED = 0x08
};

/* Drop causes, in the order they are checked (same names as codec.CAUSES). */
enum lp_cause {
    LP_ERR_OVERRUN = 0,
    LP_ERR_COBS,
    LP_ERR_SHORT,
    LP_ERR_CRC,
    LP_ERR_VERSION,
    LP_ERR_OVERSIZED,
    LP_ERR_LENGTH,
    LP_ERR_TYPE,
    LP_ERR_COUNT
};

typedef struct {
    uint8_t version;
    uint8_t type;
    uint8_t robot_id;
    uint32_t seq;
    uint32_t time_us;
    uint32_t epoch;
    uint8_t length;
    uint8_t payload[LP_MAX_PAYLOAD];
} lp_frame;

typedef struct {
    uint32_t seq_ack;
    uint32_t ack_age_us;
    uint16_t rx_count;
    uint16_t rx_dropped;
    int32_t encoder_left;
    int32_t encoder_right;
    uint16_t battery_mv;
    uint8_t flags;
    uint32_t challenge;
} lp_status;

typedef struct {
    uint8_t buf[LP_MAX_ENCODED];
    size_t len;
    int overrun;
    uint32_t frames;
    uint32_t errors[LP_ERR_COUNT];
} lp_decoder;

uint16_t lp_crc16(const uint8_t *data, size_t n);

/* COBS: out must hold n + n/254 + 1 bytes; returns the encoded size (no delimiter). */
size_t lp_cobs_encode(const uint8_t *in, size_t n, uint8_t *out);
/* Returns the decoded size, or -1 when malformed or longer than cap. */
int lp_cobs_decode(const uint8_t *in, size_t n, uint8_t *out, size_t cap);

/* One frame for the wire into out (cap >= LP_MAX_WIRE is always enough); returns its size
 * including the 0x00 delimiter, or 0 if the payload is too long or cap too small. */
size_t lp_encode_frame(uint8_t type, uint8_t robot_id, uint32_t seq, uint32_t time_us, uint32_t epoch,
                       const uint8_t *payload, uint8_t length, uint8_t *out, size_t cap);
size_t lp_make_command(uint8_t robot_id, uint32_t seq, uint32_t time_us, uint32_t epoch,
                       float wheel_left, float wheel_right, uint8_t *out, size_t cap);
size_t lp_make_empty(uint8_t type, uint8_t robot_id, uint32_t seq, uint32_t time_us, uint32_t epoch,
                     uint8_t *out, size_t cap); /* HEARTBEAT, STOP */
size_t lp_make_resume(uint8_t robot_id, uint32_t seq, uint32_t time_us, uint32_t epoch,
                      uint32_t challenge, uint8_t *out, size_t cap);
size_t lp_make_status(uint8_t robot_id, uint32_t seq, uint32_t time_us, uint32_t epoch,
                      const lp_status *status, uint8_t *out, size_t cap);

/* Check an unstuffed frame; returns -1 (ok) or the lp_cause that rejects it. */
int lp_unpack_frame(const uint8_t *raw, size_t n, lp_frame *frame);

void lp_decoder_init(lp_decoder *d);
/* Feed one byte; returns 1 and fills *frame when a valid frame completes, else 0. */
int lp_decoder_feed(lp_decoder *d, uint8_t byte, lp_frame *frame);
uint32_t lp_decoder_dropped(const lp_decoder *d);

void lp_parse_command(const lp_frame *frame, float *wheel_left, float *wheel_right);
uint32_t lp_parse_resume(const lp_frame *frame);
void lp_parse_status(const lp_frame *frame, lp_status *status);
/* 1 if u32 seq comes after last (serial-number arithmetic). */
int lp_seq_newer(uint32_t seq, uint32_t last);

/* ---- the robot's acceptance rules (PROTOCOL.md "Sessions and freshness") ---------------- */

/* Why a robot drops a valid frame (same names and order as session.ROBOT_CAUSES). */
enum lp_rcause {
    LP_R_ROBOT_ID = 0,
    LP_R_UNEXPECTED,
    LP_R_EPOCH,
    LP_R_STALE,
    LP_R_LATE,
    LP_R_CHALLENGE,
    LP_R_LATCHED,
    LP_R_REJECTED,
    LP_R_COUNT
};

/* What the robot does with a frame (same values as session.Action). */
enum lp_action {
    LP_A_DROP = 0,  /* nothing (the cause is counted) */
    LP_A_DRIVE,     /* set the wheel speeds to the COMMAND's (lp_session.left/right) */
    LP_A_STOP,      /* motors off, latched */
    LP_A_RESUME,    /* latch cleared */
    LP_A_STATUS,    /* nothing to actuate */
    LP_A_REJECT     /* a COMMAND out of range: motors off, flag REJECTED */
};

/* One-way delay of host frames relative to the quickest seen this session [us]. */
typedef struct {
    int have;
    uint32_t offset_min;
    uint32_t last_rx_us;
} lp_clock;

typedef struct {
    uint8_t robot_id;
    float wheel_limit;   /* |wheel speed| above which a COMMAND is rejected [rad/s] */
    uint32_t epoch;      /* the current session, 0 = none */
    uint32_t challenge;  /* what the next RESUME must echo */
    int latched;
    uint32_t window;     /* sequence of the newest host frame accepted this session */
    uint32_t seq_ack;
    uint16_t rx_count;
    lp_clock clock;
    float left, right;   /* the last applied COMMAND [rad/s] */
    uint32_t dropped[LP_R_COUNT];
} lp_session;

void lp_clock_reset(lp_clock *c);
/* The frame's lateness [us] (0 for the quickest yet); updates the minimum. */
int32_t lp_clock_observe(lp_clock *c, uint32_t host_time_us, uint32_t rx_us);

/* Boots latched with no session; challenge: a random u32. */
void lp_session_init(lp_session *s, uint8_t robot_id, float wheel_limit, uint32_t challenge);
/* Decide on one valid frame received at robot time rx_us. random_u32 is a fresh random
 * number (used when the rules pick a new challenge). Returns an lp_action; *cause is the
 * lp_rcause of a drop or a rejection, else -1; *answer is 1 when a STATUS should go out now. */
int lp_session_handle(lp_session *s, const lp_frame *f, uint32_t rx_us, uint32_t random_u32,
                      int *cause, int *answer);

#ifdef __cplusplus
}
#endif
#endif
