/*
 * labctl Bluetooth serial robot protocol, version 1 (see ../PROTOCOL.md): portable C99 codec.
 *
 * No malloc, no I/O, no globals: builders write one framed message (COBS-stuffed,
 * 0x00-terminated) into a caller's buffer; lp_decoder_feed() takes one received byte at a
 * time and reports a frame when one completes, counting what it drops by cause.
 * The Python twin is ../codec.py; the host test checks both byte for byte.
 */
#ifndef LABCTL_PROTO_H
#define LABCTL_PROTO_H

#include <stddef.h>
#include <stdint.h>

#ifdef __cplusplus
extern "C" {
#endif

#define LP_VERSION 1u
#define LP_BROADCAST_ID 255u
#define LP_HEADER_SIZE 10u
#define LP_CRC_SIZE 2u
#define LP_MAX_PAYLOAD 32u
#define LP_MIN_FRAME (LP_HEADER_SIZE + LP_CRC_SIZE)                 /* 12 */
#define LP_MAX_FRAME (LP_HEADER_SIZE + LP_MAX_PAYLOAD + LP_CRC_SIZE) /* 44 */
#define LP_MAX_ENCODED (LP_MAX_FRAME + 1u)                          /* 45, without delimiter */
#define LP_MAX_WIRE (LP_MAX_ENCODED + 1u)                           /* 46, with delimiter */
#define LP_WATCHDOG_MS 200u
#define LP_STATUS_PERIOD_MS 50u

#define LP_COMMAND_PAYLOAD 8u
#define LP_STATUS_PAYLOAD 21u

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
    uint16_t seq;
    uint32_t time_us;
    uint8_t length;
    uint8_t payload[LP_MAX_PAYLOAD];
} lp_frame;

typedef struct {
    uint16_t seq_ack;
    uint32_t ack_age_us;
    uint16_t rx_count;
    uint16_t rx_dropped;
    int32_t encoder_left;
    int32_t encoder_right;
    uint16_t battery_mv;
    uint8_t flags;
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
size_t lp_encode_frame(uint8_t type, uint8_t robot_id, uint16_t seq, uint32_t time_us,
                       const uint8_t *payload, uint8_t length, uint8_t *out, size_t cap);
size_t lp_make_command(uint8_t robot_id, uint16_t seq, uint32_t time_us, float wheel_left,
                       float wheel_right, uint8_t *out, size_t cap);
size_t lp_make_empty(uint8_t type, uint8_t robot_id, uint16_t seq, uint32_t time_us, uint8_t *out,
                     size_t cap); /* HEARTBEAT, STOP, RESUME */
size_t lp_make_status(uint8_t robot_id, uint16_t seq, uint32_t time_us, const lp_status *status,
                      uint8_t *out, size_t cap);

/* Check an unstuffed frame; returns -1 (ok) or the lp_cause that rejects it. */
int lp_unpack_frame(const uint8_t *raw, size_t n, lp_frame *frame);

void lp_decoder_init(lp_decoder *d);
/* Feed one byte; returns 1 and fills *frame when a valid frame completes, else 0. */
int lp_decoder_feed(lp_decoder *d, uint8_t byte, lp_frame *frame);
uint32_t lp_decoder_dropped(const lp_decoder *d);

void lp_parse_command(const lp_frame *frame, float *wheel_left, float *wheel_right);
void lp_parse_status(const lp_frame *frame, lp_status *status);
/* 1 if u16 seq comes after last (serial-number arithmetic). */
int lp_seq_newer(uint16_t seq, uint16_t last);

#ifdef __cplusplus
}
#endif
#endif
