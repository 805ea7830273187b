/*
 * Host-side harness for the C codec, used by tests/test_bluetooth_codec.py.
 *
 *   cc -std=c99 -Wall -Wextra -pedantic -o lp_tool lp_tool.c labctl_proto.c
 *   lp_tool encode  < lines   one message per line, prints the wire bytes as hex, one line each:
 *       command ID SEQ TIME LEFT_BITS RIGHT_BITS   (float32 bit patterns in hex, exact)
 *       heartbeat|stop|resume ID SEQ TIME
 *       status ID SEQ TIME SEQ_ACK AGE RX_COUNT RX_DROPPED ENC_L ENC_R BATTERY FLAGS
 *   lp_tool decode  < hex     a byte stream in hex (whitespace ignored); prints per frame
 *       frame TYPE ID SEQ TIME PAYLOAD_HEX   then   errors N0 N1 ... (lp_cause order) frames N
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
        unsigned id, seq;
        unsigned long t;
        size_t n = 0;
        if (sscanf(line, "%31s %u %u %lu", kind, &id, &seq, &t) != 4) {
            continue;
        }
        if (strcmp(kind, "command") == 0) {
            unsigned long lb, rb;
            uint32_t l32, r32;
            float l, r;
            if (sscanf(line, "%*s %*u %*u %*u %lx %lx", &lb, &rb) != 2) {
                return 2;
            }
            l32 = (uint32_t)lb;
            r32 = (uint32_t)rb;
            memcpy(&l, &l32, sizeof l);
            memcpy(&r, &r32, sizeof r);
            n = lp_make_command((uint8_t)id, (uint16_t)seq, (uint32_t)t, l, r, out, sizeof out);
        } else if (strcmp(kind, "heartbeat") == 0) {
            n = lp_make_empty(LP_HEARTBEAT, (uint8_t)id, (uint16_t)seq, (uint32_t)t, out, sizeof out);
        } else if (strcmp(kind, "stop") == 0) {
            n = lp_make_empty(LP_STOP, (uint8_t)id, (uint16_t)seq, (uint32_t)t, out, sizeof out);
        } else if (strcmp(kind, "resume") == 0) {
            n = lp_make_empty(LP_RESUME, (uint8_t)id, (uint16_t)seq, (uint32_t)t, out, sizeof out);
        } else if (strcmp(kind, "status") == 0) {
            lp_status s;
            unsigned ack, rxc, rxd, batt, flags;
            unsigned long age;
            long el, er;
            if (sscanf(line, "%*s %*u %*u %*u %u %lu %u %u %ld %ld %u %u", &ack, &age, &rxc, &rxd, &el,
                       &er, &batt, &flags) != 8) {
                return 2;
            }
            s.seq_ack = (uint16_t)ack;
            s.ack_age_us = (uint32_t)age;
            s.rx_count = (uint16_t)rxc;
            s.rx_dropped = (uint16_t)rxd;
            s.encoder_left = (int32_t)el;
            s.encoder_right = (int32_t)er;
            s.battery_mv = (uint16_t)batt;
            s.flags = (uint8_t)flags;
            n = lp_make_status((uint8_t)id, (uint16_t)seq, (uint32_t)t, &s, out, sizeof out);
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
            printf("frame %u %u %u %lu ", f.type, f.robot_id, f.seq, (unsigned long)f.time_us);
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

int main(int argc, char **argv) {
    if (argc == 2 && strcmp(argv[1], "encode") == 0) {
        return encode();
    }
    if (argc == 2 && strcmp(argv[1], "decode") == 0) {
        return decode();
    }
    fprintf(stderr, "usage: %s encode|decode\n", argv[0]);
    return 2;
}
