/*
 * Host-side harness for the C codec, used by tests/test_bluetooth_codec.py.
 *
 *   cc -std=c99 -Wall -Wextra -pedantic -o lp_tool lp_tool.c labctl_proto.c
 *   lp_tool encode  < lines   one message per line, prints the wire bytes as hex, one line each:
 *       command ID SEQ TIME EPOCH LEFT_BITS RIGHT_BITS   (float32 bit patterns in hex, exact)
 *       heartbeat|stop ID SEQ TIME EPOCH
 *       resume ID SEQ TIME EPOCH CHALLENGE
 *       status ID SEQ TIME EPOCH SEQ_ACK AGE RX_COUNT RX_DROPPED ENC_L ENC_R BATTERY FLAGS CHALLENGE
 *   lp_tool decode  < hex     a byte stream in hex (whitespace ignored); prints per frame
 *       frame TYPE ID SEQ TIME EPOCH PAYLOAD_HEX   then   errors N0 N1 ... (lp_cause order) frames N
 *   lp_tool session < lines   the robot rules: first "init ID LIMIT_BITS CHALLENGE", then one
 *       received frame per line "WIRE_HEX RX_US RANDOM"; prints per valid frame
 *       ACTION CAUSE ANSWER EPOCH CHALLENGE LATCHED WINDOW SEQ_ACK RX_COUNT
 *       then   dropped N0 N1 ... (lp_rcause order)
 */
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "labctl_proto.h"

static void print_hex(const uint8_t *p, size_t n) {
    size_t i;
    for (i = 0; i < n; ++i) {
        printf("%02x", p[i]);
    }
    printf("\n");
}

static int encode(void) {
    char line[512], kind[32];
    uint8_t out[LP_MAX_WIRE];
    while (fgets(line, sizeof line, stdin)) {
        unsigned id;
        unsigned long seq, t, epoch;
        size_t n = 0;
        if (sscanf(line, "%31s %u %lu %lu %lu", kind, &id, &seq, &t, &epoch) != 5) {
            continue;
        }
        if (strcmp(kind, "command") == 0) {
            unsigned long lb, rb;
            uint32_t l32, r32;
            float l, r;
            if (sscanf(line, "%*s %*u %*u %*u %*u %lx %lx", &lb, &rb) != 2) {
                return 2;
            }
            l32 = (uint32_t)lb;
            r32 = (uint32_t)rb;
            memcpy(&l, &l32, sizeof l);
            memcpy(&r, &r32, sizeof r);
            n = lp_make_command((uint8_t)id, (uint32_t)seq, (uint32_t)t, (uint32_t)epoch, l, r, out,
                                sizeof out);
        } else if (strcmp(kind, "heartbeat") == 0) {
            n = lp_make_empty(LP_HEARTBEAT, (uint8_t)id, (uint32_t)seq, (uint32_t)t, (uint32_t)epoch, out,
                              sizeof out);
        } else if (strcmp(kind, "stop") == 0) {
            n = lp_make_empty(LP_STOP, (uint8_t)id, (uint32_t)seq, (uint32_t)t, (uint32_t)epoch, out,
                              sizeof out);
        } else if (strcmp(kind, "resume") == 0) {
            unsigned long challenge;
            if (sscanf(line, "%*s %*u %*u %*u %*u %lu", &challenge) != 1) {
                return 2;
            }
            n = lp_make_resume((uint8_t)id, (uint32_t)seq, (uint32_t)t, (uint32_t)epoch,
                               (uint32_t)challenge, out, sizeof out);
        } else if (strcmp(kind, "status") == 0) {
            lp_status s;
            unsigned rxc, rxd, batt, flags;
            unsigned long ack, age, challenge;
            long el, er;
            if (sscanf(line, "%*s %*u %*u %*u %*u %lu %lu %u %u %ld %ld %u %u %lu", &ack, &age, &rxc, &rxd,
                       &el, &er, &batt, &flags, &challenge) != 9) {
                return 2;
            }
            s.seq_ack = (uint32_t)ack;
            s.ack_age_us = (uint32_t)age;
            s.rx_count = (uint16_t)rxc;
            s.rx_dropped = (uint16_t)rxd;
            s.encoder_left = (int32_t)el;
            s.encoder_right = (int32_t)er;
            s.battery_mv = (uint16_t)batt;
            s.flags = (uint8_t)flags;
            s.challenge = (uint32_t)challenge;
            n = lp_make_status((uint8_t)id, (uint32_t)seq, (uint32_t)t, (uint32_t)epoch, &s, out,
                               sizeof out);
        } else {
            return 2;
        }
        print_hex(out, n);
    }
    return 0;
}

static int decode(void) {
    lp_decoder d;
    lp_frame f;
    int c, hi = -1, i;
    lp_decoder_init(&d);
    while ((c = getchar()) != EOF) {
        int v;
        if (c >= '0' && c <= '9') {
            v = c - '0';
        } else if (c >= 'a' && c <= 'f') {
            v = c - 'a' + 10;
        } else if (c >= 'A' && c <= 'F') {
            v = c - 'A' + 10;
        } else {
            continue;
        }
        if (hi < 0) {
            hi = v;
            continue;
        }
        if (lp_decoder_feed(&d, (uint8_t)((hi << 4) | v), &f)) {
            printf("frame %u %u %lu %lu %lu ", f.type, f.robot_id, (unsigned long)f.seq,
                   (unsigned long)f.time_us, (unsigned long)f.epoch);
            print_hex(f.payload, f.length);
        }
        hi = -1;
    }
    printf("errors");
    for (i = 0; i < LP_ERR_COUNT; ++i) {
        printf(" %lu", (unsigned long)d.errors[i]);
    }
    printf(" frames %lu\n", (unsigned long)d.frames);
    return 0;
}

static int hex_value(int c) {
    if (c >= '0' && c <= '9') {
        return c - '0';
    }
    if (c >= 'a' && c <= 'f') {
        return c - 'a' + 10;
    }
    return -1;
}

static int session(void) {
    char line[512];
    lp_session s;
    lp_decoder d;
    lp_frame f;
    unsigned id;
    unsigned long limit_bits, challenge;
    uint32_t l32;
    float limit;
    int i;
    if (!fgets(line, sizeof line, stdin) || sscanf(line, "init %u %lx %lu", &id, &limit_bits, &challenge) != 3) {
        return 2;
    }
    l32 = (uint32_t)limit_bits;
    memcpy(&limit, &l32, sizeof limit);
    lp_session_init(&s, (uint8_t)id, limit, (uint32_t)challenge);
    lp_decoder_init(&d);
    while (fgets(line, sizeof line, stdin)) {
        char hex[256];
        unsigned long rx, random_u32;
        size_t k;
        if (sscanf(line, "%255s %lu %lu", hex, &rx, &random_u32) != 3) {
            return 2;
        }
        for (k = 0; hex[k] && hex[k + 1]; k += 2) {
            int hi = hex_value(hex[k]), lo = hex_value(hex[k + 1]);
            if (hi < 0 || lo < 0) {
                return 2;
            }
            if (lp_decoder_feed(&d, (uint8_t)((hi << 4) | lo), &f)) {
                int cause, answer;
                int action = lp_session_handle(&s, &f, (uint32_t)rx, (uint32_t)random_u32, &cause, &answer);
                printf("%d %d %d %lu %lu %d %lu %lu %u\n", action, cause, answer, (unsigned long)s.epoch,
                       (unsigned long)s.challenge, s.latched, (unsigned long)s.window,
                       (unsigned long)s.seq_ack, (unsigned)s.rx_count);
            }
        }
    }
    printf("dropped");
    for (i = 0; i < LP_R_COUNT; ++i) {
        printf(" %lu", (unsigned long)s.dropped[i]);
    }
    printf("\n");
    return 0;
}

int main(int argc, char **argv) {
    if (argc == 2 && strcmp(argv[1], "encode") == 0) {
        return encode();
    }
    if (argc == 2 && strcmp(argv[1], "decode") == 0) {
        return decode();
    }
    if (argc == 2 && strcmp(argv[1], "session") == 0) {
        return session();
    }
    fprintf(stderr, "usage: %s encode|decode|session\n", argv[0]);
    return 2;
}
