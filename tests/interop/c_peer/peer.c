/*
 * A CycloneDDS 0.10.x C peer for the interoperability test (tests/interop/test_cyclonedds_010.py).
 *
 * Built at test time from masq_deploy/drivers/go2/idl/{unitree_go,unitree_api}.idl with idlc, so its type
 * descriptors (names, layout, XTypes type information) are the ones a 0.10.x C/C++ program on the robot
 * side gets from the same IDL. It shares no code with the Python side: the CRC below is computed over the
 * C structs that idlc generates, bit by bit.
 *
 * Modes (stdout: one JSON object per line; stderr: diagnostics):
 *   typeinfo                         type names, C struct sizes and serialized type information
 *   sub-lowcmd DOMAIN N [TIMEOUT_S]  print the first N LowCmd samples received on rt/lowcmd
 *   pub-lowstate DOMAIN N [READERS]  wait for READERS matched readers, publish N LowState samples at 200 Hz
 *   stand DOMAIN SECONDS             release sport mode over motion_switcher, then PD-stand at 500 Hz
 *
 * Discovery and interface come from CYCLONEDDS_URI, as for any CycloneDDS program.
 */

#define _POSIX_C_SOURCE 200809L

#include <errno.h>
#include <inttypes.h>
#include <stdbool.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>

#include "dds/dds.h"
#include "dds/ddsi/ddsi_serdata.h"
#include "dds/version.h"
#include "unitree_api.h"
#include "unitree_go.h"

typedef unitree_go_msg_dds__LowCmd_ LowCmd;
typedef unitree_go_msg_dds__LowState_ LowState;
typedef unitree_api_msg_dds__Request_ Request;
typedef unitree_api_msg_dds__Response_ Response;

/* The Go2's CRC is defined over exactly these layouts; a different size means a different C layout. */
_Static_assert(sizeof(LowCmd) == 812, "LowCmd_ C struct must be 812 bytes");
_Static_assert(sizeof(LowState) == 1180, "LowState_ C struct must be 1180 bytes");

#define NUM_MOTORS 20
#define NUM_LEGS 12
#define POS_STOP_F 2.146e9f
#define VEL_STOP_F 16000.0f
#define CRC_POLY 0x04C11DB7u

static const char *TOPIC_LOWCMD = "rt/lowcmd";
static const char *TOPIC_LOWSTATE = "rt/lowstate";
static const char *TOPIC_MS_REQUEST = "rt/api/motion_switcher/request";
static const char *TOPIC_MS_RESPONSE = "rt/api/motion_switcher/response";

enum { API_CHECK_MODE = 1001, API_RELEASE_MODE = 1003 };

/* ------------------------------------------------------------------------------------------------ */
/* Utilities                                                                                        */

static double now_s(void)
{
  struct timespec ts;
  clock_gettime(CLOCK_MONOTONIC, &ts);
  return (double)ts.tv_sec + 1e-9 * (double)ts.tv_nsec;
}

static void sleep_until(double t)
{
  struct timespec ts;
  ts.tv_sec = (time_t)t;
  ts.tv_nsec = (long)((t - (double)ts.tv_sec) * 1e9);
  if (ts.tv_nsec >= 1000000000L) {
    ts.tv_sec += 1;
    ts.tv_nsec -= 1000000000L;
  }
  while (clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME, &ts, NULL) == EINTR) {
  }
}

static void sleep_s(double dt)
{
  sleep_until(now_s() + dt);
}

static void die(const char *what, dds_return_t rc)
{
  printf("{\"event\": \"error\", \"what\": \"%s\", \"rc\": %d, \"text\": \"%s\"}\n", what, (int)rc,
         rc < 0 ? dds_strretcode(rc) : "");
  fflush(stdout);
  exit(2);
}

static dds_entity_t check(dds_entity_t e, const char *what)
{
  if (e < 0)
    die(what, e);
  return e;
}

/* The Go2 CRC: the struct read as little-endian 32-bit words, each fed most significant bit first into a
 * CRC-32 register (polynomial 0x04C11DB7, initial value all ones, no reflection, no final xor). */
static uint32_t go2_crc(const void *c_struct, size_t n_words)
{
  const uint8_t *p = c_struct;
  uint32_t reg = 0xFFFFFFFFu;
  for (size_t i = 0; i < n_words; i++) {
    const uint32_t word = (uint32_t)p[4 * i] | ((uint32_t)p[4 * i + 1] << 8) | ((uint32_t)p[4 * i + 2] << 16) |
                          ((uint32_t)p[4 * i + 3] << 24);
    for (int bit = 31; bit >= 0; bit--) {
      const uint32_t feedback = (reg >> 31) ^ ((word >> bit) & 1u);
      reg <<= 1;
      if (feedback)
        reg ^= CRC_POLY;
    }
  }
  return reg;
}

static uint32_t lowcmd_crc(const LowCmd *m)
{
  return go2_crc(m, sizeof(*m) / 4 - 1);
}

static uint32_t lowstate_crc(const LowState *m)
{
  return go2_crc(m, sizeof(*m) / 4 - 1);
}

static void print_hex(const void *data, size_t n)
{
  const uint8_t *p = data;
  for (size_t i = 0; i < n; i++)
    printf("%02x", p[i]);
}

static void print_floats(const char *name, const float *v, size_t n, size_t stride)
{
  printf("\"%s\": [", name);
  for (size_t i = 0; i < n; i++) {
    const float x = *(const float *)((const char *)v + i * stride);
    printf("%s%.9g", i ? ", " : "", (double)x);
  }
  printf("]");
}

/* The data representations a writer or reader actually uses, as a JSON list of ids (0 = XCDR1, 2 = XCDR2). */
static void print_data_representation(const char *name, dds_entity_t entity)
{
  dds_qos_t *qos = dds_create_qos();
  uint32_t n = 0;
  dds_data_representation_id_t *ids = NULL;
  printf("\"%s\": [", name);
  if (dds_get_qos(entity, qos) == DDS_RETCODE_OK && dds_qget_data_representation(qos, &n, &ids)) {
    for (uint32_t i = 0; i < n; i++)
      printf("%s%d", i ? ", " : "", (int)ids[i]);
    dds_free(ids);
  }
  printf("]");
  dds_delete_qos(qos);
}

/* QoS as masq_deploy.drivers.go2.rpc: reliable writers (100 ms blocking), best-effort readers, keep last 10. */
static dds_qos_t *writer_qos(void)
{
  dds_qos_t *qos = dds_create_qos();
  dds_qset_reliability(qos, DDS_RELIABILITY_RELIABLE, DDS_MSECS(100));
  dds_qset_history(qos, DDS_HISTORY_KEEP_LAST, 10);
  return qos;
}

static dds_qos_t *reader_qos(void)
{
  dds_qos_t *qos = dds_create_qos();
  dds_qset_reliability(qos, DDS_RELIABILITY_BEST_EFFORT, 0);
  dds_qset_history(qos, DDS_HISTORY_KEEP_LAST, 10);
  return qos;
}

static dds_entity_t make_writer(dds_entity_t dp, const dds_topic_descriptor_t *desc, const char *name)
{
  dds_entity_t topic = check(dds_create_topic(dp, desc, name, NULL, NULL), "create_topic");
  dds_qos_t *qos = writer_qos();
  dds_entity_t w = check(dds_create_writer(dp, topic, qos, NULL), "create_writer");
  dds_delete_qos(qos);
  return w;
}

static dds_entity_t make_reader(dds_entity_t dp, const dds_topic_descriptor_t *desc, const char *name)
{
  dds_entity_t topic = check(dds_create_topic(dp, desc, name, NULL, NULL), "create_topic");
  dds_qos_t *qos = reader_qos();
  dds_entity_t r = check(dds_create_reader(dp, topic, qos, NULL), "create_reader");
  dds_delete_qos(qos);
  return r;
}

static uint32_t writer_matched(dds_entity_t w)
{
  dds_publication_matched_status_t st;
  return dds_get_publication_matched_status(w, &st) == DDS_RETCODE_OK ? st.current_count : 0;
}

static uint32_t reader_matched(dds_entity_t r)
{
  dds_subscription_matched_status_t st;
  return dds_get_subscription_matched_status(r, &st) == DDS_RETCODE_OK ? st.current_count : 0;
}

static bool wait_writer_matched(dds_entity_t w, uint32_t count, double timeout_s)
{
  const double deadline = now_s() + timeout_s;
  while (writer_matched(w) < count) {
    if (now_s() > deadline)
      return false;
    sleep_s(0.005);
  }
  return true;
}

static int parse_int(const char *s, const char *what)
{
  char *end = NULL;
  long v = strtol(s, &end, 10);
  if (end == s || *end != '\0' || v < 0 || v > 1000000) {
    fprintf(stderr, "peer: %s must be a non-negative integer, got %s\n", what, s);
    exit(64);
  }
  return (int)v;
}

static double parse_double(const char *s, const char *what)
{
  char *end = NULL;
  double v = strtod(s, &end);
  if (end == s || *end != '\0' || !(v > 0.0) || v > 3600.0) {
    fprintf(stderr, "peer: %s must be a positive number of seconds, got %s\n", what, s);
    exit(64);
  }
  return v;
}

/* ------------------------------------------------------------------------------------------------ */
/* typeinfo                                                                                         */

static void print_type(const dds_topic_descriptor_t *desc, size_t c_size)
{
  printf("{\"type\": \"%s\", \"c_size\": %zu, \"typeinfo\": \"", desc->m_typename, c_size);
  print_hex(desc->type_information.data, desc->type_information.sz);
  printf("\"}\n");
}

static int run_typeinfo(void)
{
  print_type(&unitree_go_msg_dds__LowCmd__desc, sizeof(LowCmd));
  print_type(&unitree_go_msg_dds__LowState__desc, sizeof(LowState));
  print_type(&unitree_go_msg_dds__SportModeState__desc, sizeof(unitree_go_msg_dds__SportModeState_));
  print_type(&unitree_api_msg_dds__Request__desc, sizeof(Request));
  print_type(&unitree_api_msg_dds__Response__desc, sizeof(Response));
  printf("{\"event\": \"done\", \"dds_version\": \"%s\"}\n", DDS_VERSION);
  return 0;
}

/* ------------------------------------------------------------------------------------------------ */
/* sub-lowcmd                                                                                       */

static void print_lowcmd(const LowCmd *m, const uint8_t encap[4], uint32_t ser_size)
{
  const size_t stride = sizeof(m->motor_cmd[0]);
  printf("{\"event\": \"lowcmd\", \"encap\": \"%02x%02x%02x%02x\", \"ser_size\": %" PRIu32 ", ", encap[0], encap[1],
         encap[2], encap[3], ser_size);
  printf("\"head\": [%u, %u], \"level_flag\": %u, \"sn\": [%" PRIu32 ", %" PRIu32 "], \"gpio\": %u, ", m->head[0],
         m->head[1], m->level_flag, m->sn[0], m->sn[1], m->gpio);
  printf("\"mode\": [");
  for (int i = 0; i < NUM_MOTORS; i++)
    printf("%s%u", i ? ", " : "", m->motor_cmd[i].mode);
  printf("], ");
  print_floats("q", &m->motor_cmd[0].q, NUM_MOTORS, stride);
  printf(", ");
  print_floats("dq", &m->motor_cmd[0].dq, NUM_MOTORS, stride);
  printf(", ");
  print_floats("tau", &m->motor_cmd[0].tau, NUM_MOTORS, stride);
  printf(", ");
  print_floats("kp", &m->motor_cmd[0].kp, NUM_MOTORS, stride);
  printf(", ");
  print_floats("kd", &m->motor_cmd[0].kd, NUM_MOTORS, stride);
  printf(", \"crc\": %" PRIu32 ", \"crc_c\": %" PRIu32 ", \"c_hex\": \"", m->crc, lowcmd_crc(m));
  print_hex(m, sizeof(*m));
  printf("\"}\n");
  fflush(stdout);
}

static int run_sub_lowcmd(int domain, int n_wanted, double timeout_s)
{
  dds_entity_t dp = check(dds_create_participant((dds_domainid_t)domain, NULL, NULL), "create_participant");
  dds_entity_t reader = make_reader(dp, &unitree_go_msg_dds__LowCmd__desc, TOPIC_LOWCMD);
  dds_entity_t rc = check(dds_create_readcondition(reader, DDS_ANY_STATE), "create_readcondition");
  dds_entity_t ws = check(dds_create_waitset(dp), "create_waitset");
  check(dds_waitset_attach(ws, rc, 0), "waitset_attach");
  printf("{\"event\": \"ready\", \"type\": \"%s\", ", unitree_go_msg_dds__LowCmd__desc.m_typename);
  print_data_representation("data_representation", reader);
  printf("}\n");
  fflush(stdout);

  const double deadline = now_s() + timeout_s;
  uint32_t max_matched = 0;
  int received = 0, crc_mismatch = 0;
  while (received < n_wanted && now_s() < deadline) {
    const uint32_t m = reader_matched(reader);
    if (m > max_matched)
      max_matched = m;
    dds_waitset_wait(ws, NULL, 0, DDS_MSECS(50));
    struct ddsi_serdata *sd[8];
    dds_sample_info_t info[8];
    const dds_return_t n = dds_takecdr(reader, sd, 8, info, DDS_ANY_STATE);
    if (n < 0)
      die("takecdr", n);
    for (int i = 0; i < n; i++) {
      if (info[i].valid_data && received < n_wanted) {
        /* Zeroed first so that the C padding bytes are zero, as the CRC requires. */
        LowCmd msg;
        memset(&msg, 0, sizeof(msg));
        uint8_t encap[4] = {0};
        ddsi_serdata_to_ser(sd[i], 0, 4, encap);
        if (!ddsi_serdata_to_sample(sd[i], &msg, NULL, NULL))
          die("serdata_to_sample", DDS_RETCODE_ERROR);
        if (lowcmd_crc(&msg) != msg.crc)
          crc_mismatch++;
        print_lowcmd(&msg, encap, ddsi_serdata_size(sd[i]));
        received++;
      }
      ddsi_serdata_unref(sd[i]);
    }
  }
  printf("{\"event\": \"done\", \"received\": %d, \"crc_mismatch\": %d, \"matched_writers_max\": %" PRIu32
         ", \"timed_out\": %s}\n",
         received, crc_mismatch, max_matched, received < n_wanted ? "true" : "false");
  fflush(stdout);
  dds_delete(dp);
  return received < n_wanted ? 1 : 0;
}

/* ------------------------------------------------------------------------------------------------ */
/* pub-lowstate                                                                                     */

/* Sample k of the known sequence; tests/interop/test_cyclonedds_010.py checks the same formulas. Values are
 * binary fractions so that they are exact in float32, and several 8-bit fields are above 127 so that a
 * signed reading shows. */
static void fill_lowstate(LowState *m, uint32_t k)
{
  memset(m, 0, sizeof(*m));
  m->head[0] = 0xFE;
  m->head[1] = 0xEF;
  m->level_flag = 0xFF;
  m->sn[0] = k;
  m->sn[1] = 0xA5000000u + k;
  m->version[0] = 1;
  m->version[1] = 2;
  m->bandwidth = 0xBEEF;
  m->imu_state.quaternion[0] = 1.0f;
  m->imu_state.gyroscope[0] = 0.125f;
  m->imu_state.gyroscope[1] = -0.25f;
  m->imu_state.gyroscope[2] = 0.5f;
  m->imu_state.accelerometer[2] = 9.8125f;
  m->imu_state.rpy[2] = -0.0625f * (float)k;
  m->imu_state.temperature = 250;
  for (int i = 0; i < NUM_MOTORS; i++) {
    m->motor_state[i].mode = i < NUM_LEGS ? 1 : 0;
    m->motor_state[i].q = -1.0f + 0.125f * (float)i + 0.0625f * (float)k;
    m->motor_state[i].dq = 0.5f * (float)i - 3.0f;
    m->motor_state[i].ddq = 0.25f * (float)k;
    m->motor_state[i].tau_est = -0.75f * (float)i;
    m->motor_state[i].temperature = (uint8_t)(200 + i);
    m->motor_state[i].lost = (uint32_t)(i * 1000) + k;
    m->motor_state[i].reserve[1] = 0xDEADBEEFu;
  }
  m->bms_state.version_high = 1;
  m->bms_state.version_low = 7;
  m->bms_state.status = 0x81;
  m->bms_state.soc = 87;
  m->bms_state.current = -1234;
  m->bms_state.cycle = 42;
  m->bms_state.bq_ntc[0] = 31;
  m->bms_state.mcu_ntc[1] = 33;
  for (int i = 0; i < 15; i++)
    m->bms_state.cell_vol[i] = (uint16_t)(3600 + i);
  for (int i = 0; i < 4; i++) {
    m->foot_force[i] = (int16_t)(-100 * (i + 1) - (int)k);
    m->foot_force_est[i] = (int16_t)(25 * i);
    m->fan_frequency[i] = (uint16_t)(1000 * i + 7);
  }
  m->tick = 1000u + 2u * k;
  for (int i = 0; i < 40; i++)
    m->wireless_remote[i] = (uint8_t)(0xF0 ^ (i * 7));
  m->bit_flag = 0x3C;
  m->adc_reel = 1.5f;
  m->temperature_ntc1 = 129;
  m->temperature_ntc2 = 254;
  m->power_v = 28.75f;
  m->power_a = -2.5f;
  m->reserve = 0x01020304u;
  m->crc = lowstate_crc(m);
}

static int run_pub_lowstate(int domain, int n_samples, int n_readers)
{
  dds_entity_t dp = check(dds_create_participant((dds_domainid_t)domain, NULL, NULL), "create_participant");
  dds_entity_t writer = make_writer(dp, &unitree_go_msg_dds__LowState__desc, TOPIC_LOWSTATE);
  printf("{\"event\": \"ready\", \"type\": \"%s\", ", unitree_go_msg_dds__LowState__desc.m_typename);
  print_data_representation("data_representation", writer);
  printf("}\n");
  fflush(stdout);
  if (!wait_writer_matched(writer, (uint32_t)n_readers, 10.0)) {
    printf("{\"event\": \"done\", \"sent\": 0, \"matched_readers\": %" PRIu32 ", \"timed_out\": true}\n",
           writer_matched(writer));
    fflush(stdout);
    dds_delete(dp);
    return 1;
  }
  /* Give the readers' side of the match a moment: a best-effort reader drops samples from writers it has
   * not discovered yet. */
  sleep_s(0.2);
  const uint32_t matched = writer_matched(writer);
  double t = now_s();
  for (int k = 0; k < n_samples; k++) {
    LowState msg;
    fill_lowstate(&msg, (uint32_t)k);
    const dds_return_t rc = dds_write(writer, &msg);
    if (rc != DDS_RETCODE_OK)
      die("write", rc);
    printf("{\"event\": \"lowstate\", \"k\": %d, \"tick\": %" PRIu32 ", \"crc\": %" PRIu32 ", \"c_hex\": \"", k,
           msg.tick, msg.crc);
    print_hex(&msg, sizeof(msg));
    printf("\"}\n");
    t += 0.005;
    sleep_until(t);
  }
  printf("{\"event\": \"done\", \"sent\": %d, \"matched_readers\": %" PRIu32 ", \"timed_out\": false}\n", n_samples,
         matched);
  fflush(stdout);
  /* Stay a little so that the last samples are not lost with the participant. */
  sleep_s(0.3);
  dds_delete(dp);
  return 0;
}

/* ------------------------------------------------------------------------------------------------ */
/* stand                                                                                            */

typedef struct {
  dds_entity_t req_writer, resp_reader, waitset;
  int64_t next_id;
  int calls;
} Rpc;

/* Send one request and wait (up to timeout_s) for the response that echoes its id. On success the response's
 * status code is returned and its data copied into data_out. */
static bool rpc_call(Rpc *rpc, int64_t api_id, double timeout_s, int32_t *code_out, char *data_out, size_t data_len)
{
  Request req;
  memset(&req, 0, sizeof(req));
  req.header.identity.id = rpc->next_id++;
  req.header.identity.api_id = api_id;
  static char no_parameter[] = "";
  req.parameter = no_parameter;
  rpc->calls++;
  if (dds_write(rpc->req_writer, &req) != DDS_RETCODE_OK)
    return false;
  const double deadline = now_s() + timeout_s;
  while (now_s() < deadline) {
    dds_waitset_wait(rpc->waitset, NULL, 0, DDS_MSECS(20));
    void *samples[8] = {NULL};
    dds_sample_info_t info[8];
    const dds_return_t n = dds_take(rpc->resp_reader, samples, info, 8, 8);
    bool found = false;
    for (int i = 0; i < n; i++) {
      const Response *resp = samples[i];
      if (info[i].valid_data && resp->header.identity.id == req.header.identity.id) {
        *code_out = resp->header.status.code;
        snprintf(data_out, data_len, "%s", resp->data ? resp->data : "");
        found = true;
      }
    }
    if (n > 0)
      dds_return_loan(rpc->resp_reader, samples, n);
    if (found)
      return true;
  }
  return false;
}

/* Up to three tries, as a lost best-effort response (before discovery settles) is not an error. */
static bool rpc_call_retry(Rpc *rpc, int64_t api_id, int32_t *code, char *data, size_t len)
{
  for (int attempt = 0; attempt < 3; attempt++) {
    if (rpc_call(rpc, api_id, 1.0, code, data, len))
      return true;
  }
  return false;
}

/* The value of the "name" member of a JSON object, copied into out; false if it has none. Enough JSON for
 * motion_switcher's CheckMode answer ({"form": "0", "name": "normal"}); escapes are not expected there. */
static bool json_name(const char *json, char *out, size_t len)
{
  const char *p = strstr(json, "\"name\"");
  if (!p)
    return false;
  p += 6;
  while (*p == ' ' || *p == '\t' || *p == '\n' || *p == '\r')
    p++;
  if (*p++ != ':')
    return false;
  while (*p == ' ' || *p == '\t' || *p == '\n' || *p == '\r')
    p++;
  if (*p++ != '"')
    return false;
  size_t n = 0;
  while (p[n] && p[n] != '"')
    n++;
  if (p[n] != '"')
    return false;
  if (n >= len)
    n = len - 1;
  memcpy(out, p, n);
  out[n] = '\0';
  return true;
}

typedef struct {
  LowState state;
  bool have_state;
  long ok, bad_crc;
} StateIn;

static void poll_lowstate(dds_entity_t reader, StateIn *in)
{
  for (;;) {
    LowState msg;
    memset(&msg, 0, sizeof(msg));
    void *ptr = &msg;
    dds_sample_info_t info;
    const dds_return_t n = dds_take(reader, &ptr, &info, 1, 1);
    if (n <= 0)
      return;
    if (!info.valid_data)
      continue;
    if (lowstate_crc(&msg) != msg.crc) {
      in->bad_crc++;
      continue;
    }
    in->ok++;
    in->state = msg;
    in->have_state = true;
  }
}

static void print_q(const char *name, const float *q)
{
  printf("\"%s\": [", name);
  for (int i = 0; i < NUM_LEGS; i++)
    printf("%s%.6g", i ? ", " : "", (double)q[i]);
  printf("]");
}

static int run_stand(int domain, double seconds)
{
  static const float default_pose[NUM_LEGS] = {-0.1f, 0.8f, -1.5f, 0.1f, 0.8f, -1.5f,
                                               -0.1f, 1.0f, -1.5f, 0.1f, 1.0f, -1.5f};
  const float kp = 60.0f, kd = 5.0f, ramp_s = 1.5f;
  const double t_start = now_s();

  dds_entity_t dp = check(dds_create_participant((dds_domainid_t)domain, NULL, NULL), "create_participant");
  dds_entity_t state_reader = make_reader(dp, &unitree_go_msg_dds__LowState__desc, TOPIC_LOWSTATE);
  dds_entity_t cmd_writer = make_writer(dp, &unitree_go_msg_dds__LowCmd__desc, TOPIC_LOWCMD);
  Rpc rpc = {0};
  rpc.req_writer = make_writer(dp, &unitree_api_msg_dds__Request__desc, TOPIC_MS_REQUEST);
  rpc.resp_reader = make_reader(dp, &unitree_api_msg_dds__Response__desc, TOPIC_MS_RESPONSE);
  rpc.waitset = check(dds_create_waitset(dp), "create_waitset");
  check(dds_waitset_attach(rpc.waitset, check(dds_create_readcondition(rpc.resp_reader, DDS_ANY_STATE), "rc"), 0),
        "waitset_attach");
  rpc.next_id = (int64_t)(now_s() * 1e6);
  printf("{\"event\": \"ready\"}\n");
  fflush(stdout);

  StateIn in = {0};
  const char *failure = NULL;

  /* 1. The robot is there: a valid LowState arrives. */
  while (!in.have_state && now_s() - t_start < 5.0) {
    poll_lowstate(state_reader, &in);
    sleep_s(0.002);
  }
  if (!in.have_state)
    failure = "no valid LowState within 5 s";

  /* 2. Release sport mode: ReleaseMode, then CheckMode until it names no mode. */
  char modes_seen[256] = "";
  bool released = false;
  if (!failure && !wait_writer_matched(rpc.req_writer, 1, 5.0))
    failure = "no motion_switcher server reads requests";
  for (int round = 0; !failure && round < 10 && !released; round++) {
    int32_t code = -1;
    char data[512];
    if (!rpc_call_retry(&rpc, API_CHECK_MODE, &code, data, sizeof(data)) || code != 0) {
      failure = "CheckMode got no successful answer";
      break;
    }
    char name[64];
    if (!json_name(data, name, sizeof(name))) {
      failure = "CheckMode answer has no \"name\"";
      break;
    }
    if (name[0] == '\0') {
      released = true;
      break;
    }
    if (!strstr(modes_seen, name)) {
      const size_t used = strlen(modes_seen);
      snprintf(modes_seen + used, sizeof(modes_seen) - used, "%s\"%s\"", used ? ", " : "", name);
    }
    if (!rpc_call_retry(&rpc, API_RELEASE_MODE, &code, data, sizeof(data)) || code != 0) {
      failure = "ReleaseMode got no successful answer";
      break;
    }
    sleep_s(0.1);
  }
  if (!failure && !released)
    failure = "sport mode still active after 10 ReleaseMode calls";

  /* 3. Low-level control at 500 Hz: interpolate from the measured pose to the default pose, then hold. */
  long sent = 0, late = 0;
  float q0[NUM_LEGS], q_target[NUM_LEGS] = {0};
  if (!failure) {
    poll_lowstate(state_reader, &in);
    for (int i = 0; i < NUM_LEGS; i++)
      q0[i] = in.state.motor_state[i].q;
    LowCmd cmd;
    memset(&cmd, 0, sizeof(cmd));
    cmd.head[0] = 0xFE;
    cmd.head[1] = 0xEF;
    cmd.level_flag = 0xFF;
    cmd.gpio = 0;
    for (int i = 0; i < NUM_MOTORS; i++) {
      cmd.motor_cmd[i].mode = i < NUM_LEGS ? 0x01 : 0x00;
      cmd.motor_cmd[i].q = POS_STOP_F;
      cmd.motor_cmd[i].dq = VEL_STOP_F;
    }
    const double period = 0.002, t0 = now_s();
    const double end = t_start + seconds;
    double next = t0;
    while (now_s() < end) {
      poll_lowstate(state_reader, &in);
      const float s = (float)((now_s() - t0) / ramp_s);
      const float a = s < 1.0f ? s : 1.0f;
      for (int i = 0; i < NUM_LEGS; i++) {
        q_target[i] = (1.0f - a) * q0[i] + a * default_pose[i];
        cmd.motor_cmd[i].q = q_target[i];
        cmd.motor_cmd[i].dq = 0.0f;
        cmd.motor_cmd[i].kp = kp;
        cmd.motor_cmd[i].kd = kd;
        cmd.motor_cmd[i].tau = 0.0f;
      }
      cmd.crc = lowcmd_crc(&cmd);
      const dds_return_t rc = dds_write(cmd_writer, &cmd);
      if (rc != DDS_RETCODE_OK)
        die("write lowcmd", rc);
      sent++;
      next += period;
      if (next < now_s() - 0.05) {
        late++;
        next = now_s();
      }
      sleep_until(next);
    }
  }

  float q_final[NUM_LEGS], max_err = 0.0f;
  for (int i = 0; i < NUM_LEGS; i++) {
    q_final[i] = in.state.motor_state[i].q;
    const float e = q_final[i] > default_pose[i] ? q_final[i] - default_pose[i] : default_pose[i] - q_final[i];
    if (e > max_err)
      max_err = e;
  }
  printf("{\"event\": \"done\", \"ok\": %s, \"failure\": \"%s\", \"released\": %s, \"modes_seen\": [%s], "
         "\"rpc_calls\": %d, \"lowstate_ok\": %ld, \"lowstate_bad_crc\": %ld, \"lowcmd_sent\": %ld, \"late\": %ld, "
         "\"lowcmd_matched\": %" PRIu32 ", \"lowstate_matched\": %" PRIu32 ", \"max_err\": %.6g, ",
         failure ? "false" : "true", failure ? failure : "", released ? "true" : "false", modes_seen, rpc.calls,
         in.ok, in.bad_crc, sent, late, writer_matched(cmd_writer), reader_matched(state_reader), (double)max_err);
  print_data_representation("lowcmd_data_representation", cmd_writer);
  printf(", ");
  print_q("q_final", q_final);
  printf("}\n");
  fflush(stdout);
  dds_delete(dp);
  return failure ? 1 : 0;
}

/* ------------------------------------------------------------------------------------------------ */

static void usage(void)
{
  fprintf(stderr, "usage: peer typeinfo\n"
                  "       peer sub-lowcmd DOMAIN N [TIMEOUT_S]\n"
                  "       peer pub-lowstate DOMAIN N [READERS]\n"
                  "       peer stand DOMAIN SECONDS\n");
  exit(64);
}

int main(int argc, char **argv)
{
  if (argc < 2)
    usage();
  const char *mode = argv[1];
  if (strcmp(mode, "typeinfo") == 0 && argc == 2)
    return run_typeinfo();
  if (strcmp(mode, "sub-lowcmd") == 0 && (argc == 4 || argc == 5))
    return run_sub_lowcmd(parse_int(argv[2], "DOMAIN"), parse_int(argv[3], "N"),
                          argc == 5 ? parse_double(argv[4], "TIMEOUT_S") : 10.0);
  if (strcmp(mode, "pub-lowstate") == 0 && (argc == 4 || argc == 5))
    return run_pub_lowstate(parse_int(argv[2], "DOMAIN"), parse_int(argv[3], "N"),
                            argc == 5 ? parse_int(argv[4], "READERS") : 1);
  if (strcmp(mode, "stand") == 0 && argc == 4)
    return run_stand(parse_int(argv[2], "DOMAIN"), parse_double(argv[3], "SECONDS"));
  usage();
  return 64;
}
