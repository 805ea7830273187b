/*
 * labctl robot firmware for an ESP32 (Arduino core 3.x): Bluetooth SPP <-> two DC motors.
 *
 * Speaks the labctl serial protocol v2 (../../PROTOCOL.md) with the C codec in ../../c/.
 * Before building, copy the codec next to this sketch (the Arduino builder only compiles
 * files in the sketch folder):
 *     cp ../../c/labctl_proto.h ../../c/labctl_proto.c .
 *     arduino-cli compile --fqbn esp32:esp32:esp32 .
 * Pair from Linux:  bluetoothctl pair <MAC>;  rfcomm bind 0 <MAC> 1   ->  /dev/rfcomm0
 *
 * Behaviour (as the spec fixes it): boots latched with no session; lp_session_handle() applies
 * the acceptance rules (a STOP latches and may open a session, a RESUME must echo the current
 * challenge, frames of another session, out of order or late are dropped); the motors stop
 * when no COMMAND was accepted for LP_WATCHDOG_MS; STATUS at 20 Hz and at once when the rules
 * ask for it. Challenges come from esp_random() (a hardware RNG while the radio is on).
 * Wheel speed control: feed-forward plus a proportional term on encoder speed.
 */
#include <Arduino.h>
#include <BluetoothSerial.h>
#include <esp_random.h>
#include <math.h>

#include "labctl_proto.h"

// ---- wiring and robot constants (edit per robot) ----------------------------------
static const uint8_t ROBOT_ID = 1;
static const char *BT_NAME = "labctl-R1";
static const int PIN_PWM_LEFT = 25, PIN_DIR_LEFT = 26;
static const int PIN_PWM_RIGHT = 32, PIN_DIR_RIGHT = 33;
static const int PIN_ENC_LEFT_A = 34, PIN_ENC_LEFT_B = 35;
static const int PIN_ENC_RIGHT_A = 36, PIN_ENC_RIGHT_B = 39;
static const int PIN_BATTERY = 27;          // through a 1:2 divider
static const uint32_t PWM_HZ = 20000;
static const uint8_t PWM_BITS = 10;
static const float WHEEL_SPEED_MAX = 30.0f;  // [rad/s] at full PWM
static const float COUNTS_PER_REV = 2048.0f;
static const float KP = 0.02f;               // duty per rad/s of speed error
static const uint16_t LOW_BATTERY_MV = 6600;
static const uint32_t CONTROL_PERIOD_US = 5000;

BluetoothSerial SerialBT;
static lp_decoder decoder;
static lp_session session;
static volatile int32_t enc_left = 0, enc_right = 0;

static bool watchdog_stop = false, rejected = false;
static uint32_t tx_seq = 0;
static uint32_t last_command_us = 0, ack_us = 0, last_status_us = 0, last_control_us = 0;
static float target_left = 0.0f, target_right = 0.0f;
static int32_t prev_left = 0, prev_right = 0;

static void IRAM_ATTR on_left() { enc_left += digitalRead(PIN_ENC_LEFT_B) ? -1 : 1; }
static void IRAM_ATTR on_right() { enc_right += digitalRead(PIN_ENC_RIGHT_B) ? 1 : -1; }

static void drive(int pwm_pin, int dir_pin, float duty) {
  duty = constrain(duty, -1.0f, 1.0f);
  digitalWrite(dir_pin, duty < 0.0f ? HIGH : LOW);
  ledcWrite(pwm_pin, (uint32_t)(fabsf(duty) * ((1u << PWM_BITS) - 1u)));
}

static void motors_off() {
  target_left = target_right = 0.0f;
  drive(PIN_PWM_LEFT, PIN_DIR_LEFT, 0.0f);
  drive(PIN_PWM_RIGHT, PIN_DIR_RIGHT, 0.0f);
}

static uint16_t battery_mv() { return (uint16_t)(analogReadMilliVolts(PIN_BATTERY) * 2u); }

static void send_status(uint32_t now) {
  lp_status s;
  uint8_t out[LP_MAX_WIRE];
  uint32_t dropped = lp_decoder_dropped(&decoder);
  for (int i = 0; i < LP_R_COUNT; ++i) dropped += session.dropped[i];
  uint16_t mv = battery_mv();
  noInterrupts();
  s.encoder_left = enc_left;
  s.encoder_right = enc_right;
  interrupts();
  s.seq_ack = session.seq_ack;
  s.ack_age_us = now - ack_us;
  s.rx_count = session.rx_count;
  s.rx_dropped = dropped > 0xFFFFu ? 0xFFFFu : (uint16_t)dropped;
  s.battery_mv = mv;
  s.flags = (session.latched ? LP_FLAG_LATCHED_STOP : 0) | (watchdog_stop ? LP_FLAG_WATCHDOG_STOP : 0) |
            (mv < LOW_BATTERY_MV ? LP_FLAG_LOW_BATTERY : 0) | (rejected ? LP_FLAG_REJECTED : 0);
  s.challenge = session.challenge;
  size_t n = lp_make_status(ROBOT_ID, tx_seq++, now, session.epoch, &s, out, sizeof out);
  if (SerialBT.hasClient()) SerialBT.write(out, n);
  last_status_us = now;
}

static void handle(const lp_frame *f, uint32_t now) {
  int cause, answer;
  uint16_t acked = session.rx_count;
  int action = lp_session_handle(&session, f, now, esp_random(), &cause, &answer);
  if (session.rx_count != acked) ack_us = now;
  switch (action) {
    case LP_A_STOP:
      motors_off();
      break;
    case LP_A_REJECT:
      rejected = true;
      motors_off();
      break;
    case LP_A_DRIVE:
      target_left = session.left;
      target_right = session.right;
      last_command_us = now;
      watchdog_stop = false;
      break;
    default:
      break;
  }
  if (answer) send_status(now);
}

static void control(uint32_t now) {
  if ((target_left != 0.0f || target_right != 0.0f) &&
      (uint32_t)(now - last_command_us) > LP_WATCHDOG_MS * 1000u) {
    watchdog_stop = true;
    motors_off();
  }
  noInterrupts();
  int32_t l = enc_left, r = enc_right;
  interrupts();
  const float k = 2.0f * (float)M_PI / COUNTS_PER_REV / (CONTROL_PERIOD_US * 1e-6f);
  float speed_left = (float)(l - prev_left) * k, speed_right = (float)(r - prev_right) * k;
  prev_left = l;
  prev_right = r;
  if (session.latched || (target_left == 0.0f && target_right == 0.0f)) {
    motors_off();
    return;
  }
  drive(PIN_PWM_LEFT, PIN_DIR_LEFT, target_left / WHEEL_SPEED_MAX + KP * (target_left - speed_left));
  drive(PIN_PWM_RIGHT, PIN_DIR_RIGHT, target_right / WHEEL_SPEED_MAX + KP * (target_right - speed_right));
}

void setup() {
  pinMode(PIN_DIR_LEFT, OUTPUT);
  pinMode(PIN_DIR_RIGHT, OUTPUT);
  ledcAttach(PIN_PWM_LEFT, PWM_HZ, PWM_BITS);
  ledcAttach(PIN_PWM_RIGHT, PWM_HZ, PWM_BITS);
  motors_off();
  pinMode(PIN_ENC_LEFT_A, INPUT);
  pinMode(PIN_ENC_LEFT_B, INPUT);
  pinMode(PIN_ENC_RIGHT_A, INPUT);
  pinMode(PIN_ENC_RIGHT_B, INPUT);
  attachInterrupt(digitalPinToInterrupt(PIN_ENC_LEFT_A), on_left, RISING);
  attachInterrupt(digitalPinToInterrupt(PIN_ENC_RIGHT_A), on_right, RISING);
  lp_decoder_init(&decoder);
  SerialBT.begin(BT_NAME);  // the radio is on: esp_random() is a true RNG from here
  lp_session_init(&session, ROBOT_ID, WHEEL_SPEED_MAX * 1.001f, esp_random());
}

void loop() {
  lp_frame frame;
  while (SerialBT.available() > 0) {
    if (lp_decoder_feed(&decoder, (uint8_t)SerialBT.read(), &frame)) handle(&frame, micros());
  }
  uint32_t now = micros();
  if ((uint32_t)(now - last_control_us) >= CONTROL_PERIOD_US) {
    last_control_us = now;
    control(now);
  }
  if ((uint32_t)(now - last_status_us) >= LP_STATUS_PERIOD_MS * 1000u) send_status(now);
}
