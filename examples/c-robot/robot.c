/* A robot for the testbed in C, with no library but libc: the space protocol, version 1
 * (docs/spaces.md), spoken by hand. It does what examples/straight-robot does with the SDK:
 * straight to its goal at full speed, its trajectory told to its neighbours when they appear and
 * every fourth step, never giving way (the project's robots of lower priority plan round it).
 *
 *   master      HTTP GET /v1/spaces/self, then a WebSocket (RFC 6455) for the barrier
 *   Map Manager TCP 7100: hello, settings, one hardware frame and one report a step (JSON lines)
 *   neighbours  UDP 7200: application messages (Table 5.3)
 *   log         /var/log/rune/<space>.jsonl: settings, one step line a step, stopped
 *
 * Built static (gcc -O2 -static) inside the image build; the image holds this binary alone.
 */
#define _GNU_SOURCE
#include <arpa/inet.h>
#include <errno.h>
#include <math.h>
#include <netinet/in.h>
#include <netinet/tcp.h>
#include <poll.h>
#include <stdarg.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/random.h>
#include <sys/socket.h>
#include <sys/stat.h>
#include <sys/time.h>
#include <time.h>
#include <unistd.h>

#define PROTOCOL 1
#define MANAGEMENT_PORT 7100
#define APPLICATION_PORT 7200
#define REFRESH_STEPS 4
#define MAX_NEIGHBOURS 256
#define BIG (1 << 24) /* the largest message either side accepts */

static char space[65];
static FILE *space_log;

/* -- the log ----------------------------------------------------------------------------- */
static double wall(void) {
  struct timeval tv;
  gettimeofday(&tv, NULL);
  return tv.tv_sec + tv.tv_usec / 1e6;
}

/* One JSON line: {"event":EVENT,"time":…, then the caller's fields (already JSON, no braces). */
static void logj(const char *event, const char *fmt, ...) {
  if (!space_log) return;
  fprintf(space_log, "{\"event\":\"%s\",\"time\":%.6f", event, wall());
  if (fmt && *fmt) {
    va_list ap;
    va_start(ap, fmt);
    fputc(',', space_log);
    vfprintf(space_log, fmt, ap);
    va_end(ap);
  }
  fputs("}\n", space_log);
}

static void die(const char *what) {
  fprintf(stderr, "%s: %s\n", space, what);
  logj("crashed", "\"where\":\"c-robot\",\"error\":\"%s\"", what);
  if (space_log) fclose(space_log);
  exit(1);
}

/* -- a JSON reader: just enough to walk the compact JSON the master and the Map Manager send */
static const char *ws(const char *p) {
  while (*p == ' ' || *p == '\t' || *p == '\n' || *p == '\r') p++;
  return p;
}

/* past one JSON value starting at p (NULL if malformed) */
static const char *skip(const char *p) {
  p = ws(p);
  if (*p == '"') {
    for (p++; *p && *p != '"'; p++)
      if (*p == '\\' && p[1]) p++;
    return *p ? p + 1 : NULL;
  }
  if (*p == '{' || *p == '[') {
    char close = *p == '{' ? '}' : ']';
    p = ws(p + 1);
    if (*p == close) return p + 1;
    for (;;) {
      if (close == '}') {
        if (!(p = skip(p))) return NULL; /* the key */
        p = ws(p);
        if (*p++ != ':') return NULL;
      }
      if (!(p = skip(p))) return NULL;
      p = ws(p);
      if (*p == ',') { p = ws(p + 1); continue; }
      return *p == close ? p + 1 : NULL;
    }
  }
  if (!*p) return NULL;
  while (*p && !strchr(",}] \t\r\n", *p)) p++; /* a number, true, false, null */
  return p;
}

/* the value of KEY in the object at obj (its own keys only), or NULL */
static const char *get(const char *obj, const char *key) {
  const char *p = ws(obj);
  size_t n = strlen(key);
  if (!p || *p++ != '{') return NULL;
  for (p = ws(p); *p == '"';) {
    const char *k = p + 1, *end = skip(p);
    if (!end) return NULL;
    p = ws(end);
    if (*p++ != ':') return NULL;
    p = ws(p);
    if ((size_t)(end - k - 1) == n && !strncmp(k, key, n)) return p;
    if (!(p = skip(p))) return NULL;
    p = ws(p);
    if (*p != ',') return NULL;
    p = ws(p + 1);
  }
  return NULL;
}

static int get_str(const char *obj, const char *key, char *out, size_t size) {
  const char *v = get(obj, key), *end;
  if (!v || *v != '"' || !(end = skip(v)) || (size_t)(end - v - 2) >= size) return 0;
  memcpy(out, v + 1, end - v - 2);
  out[end - v - 2] = 0;
  return 1;
}

static int get_num(const char *obj, const char *key, double *out) {
  const char *v = get(obj, key);
  char *end;
  if (!v) return 0;
  *out = strtod(v, &end);
  return end != v;
}

/* element i of the array at arr, or NULL */
static const char *item(const char *arr, int i) {
  const char *p = ws(arr);
  if (*p++ != '[') return NULL;
  p = ws(p);
  if (*p == ']') return NULL;
  for (; i > 0; i--) {
    if (!(p = skip(p))) return NULL;
    p = ws(p);
    if (*p != ',') return NULL;
    p = ws(p + 1);
  }
  return p;
}

static int get_point(const char *obj, const char *key, double xy[2]) {
  const char *a = get(obj, key), *x, *y;
  if (!a || !(x = item(a, 0)) || !(y = item(a, 1))) return 0;
  xy[0] = strtod(x, NULL);
  xy[1] = strtod(y, NULL);
  return 1;
}

/* -- SHA-1 and base64, for the WebSocket handshake's Sec-WebSocket-Accept ------------------ */
static uint32_t rol(uint32_t x, int n) { return x << n | x >> (32 - n); }

static void sha1(const uint8_t *data, size_t len, uint8_t out[20]) {
  uint32_t h[5] = {0x67452301, 0xEFCDAB89, 0x98BADCFE, 0x10325476, 0xC3D2E1F0};
  size_t total = ((len + 8) / 64 + 1) * 64;
  uint8_t *m = calloc(total, 1);
  memcpy(m, data, len);
  m[len] = 0x80;
  for (int i = 0; i < 8; i++) m[total - 1 - i] = (uint8_t)((uint64_t)len * 8 >> (8 * i));
  for (size_t off = 0; off < total; off += 64) {
    uint32_t w[80], a = h[0], b = h[1], c = h[2], d = h[3], e = h[4];
    for (int i = 0; i < 16; i++)
      w[i] = (uint32_t)m[off + 4 * i] << 24 | m[off + 4 * i + 1] << 16 |
             m[off + 4 * i + 2] << 8 | m[off + 4 * i + 3];
    for (int i = 16; i < 80; i++) w[i] = rol(w[i - 3] ^ w[i - 8] ^ w[i - 14] ^ w[i - 16], 1);
    for (int i = 0; i < 80; i++) {
      uint32_t f, k;
      if (i < 20) f = (b & c) | (~b & d), k = 0x5A827999;
      else if (i < 40) f = b ^ c ^ d, k = 0x6ED9EBA1;
      else if (i < 60) f = (b & c) | (b & d) | (c & d), k = 0x8F1BBCDC;
      else f = b ^ c ^ d, k = 0xCA62C1D6;
      uint32_t t = rol(a, 5) + f + e + k + w[i];
      e = d, d = c, c = rol(b, 30), b = a, a = t;
    }
    h[0] += a, h[1] += b, h[2] += c, h[3] += d, h[4] += e;
  }
  free(m);
  for (int i = 0; i < 20; i++) out[i] = (uint8_t)(h[i / 4] >> (24 - 8 * (i % 4)));
}

static void base64(const uint8_t *in, size_t len, char *out) {
  static const char abc[] = "ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789+/";
  size_t o = 0;
  for (size_t i = 0; i < len; i += 3) {
    uint32_t v = (uint32_t)in[i] << 16 | (i + 1 < len ? in[i + 1] << 8 : 0) |
                 (i + 2 < len ? in[i + 2] : 0);
    out[o++] = abc[v >> 18 & 63];
    out[o++] = abc[v >> 12 & 63];
    out[o++] = i + 1 < len ? abc[v >> 6 & 63] : '=';
    out[o++] = i + 2 < len ? abc[v & 63] : '=';
  }
  out[o] = 0;
}

/* -- sockets ------------------------------------------------------------------------------ */
/* A TCP connection to an IPv4 address (every address the master hands a space is one: no
 * name lookup, so the static binary needs none of glibc's NSS), or -1. */
static int tcp(const char *host, int port) {
  struct sockaddr_in to = {.sin_family = AF_INET, .sin_port = htons(port)};
  if (inet_pton(AF_INET, host, &to.sin_addr) != 1) die("not an IPv4 address");
  int s = socket(AF_INET, SOCK_STREAM, 0), one = 1;
  if (connect(s, (struct sockaddr *)&to, sizeof to) < 0) {
    close(s);
    return -1;
  }
  setsockopt(s, IPPROTO_TCP, TCP_NODELAY, &one, sizeof one);
  return s;
}

static void send_all(int s, const void *buf, size_t n) {
  const char *p = buf;
  while (n) {
    ssize_t k = send(s, p, n, MSG_NOSIGNAL);
    if (k <= 0) die("a connection closed while sending");
    p += k, n -= k;
  }
}

static void recv_all(int s, void *buf, size_t n) {
  char *p = buf;
  while (n) {
    ssize_t k = recv(s, p, n, 0);
    if (k <= 0) die("the master closed the barrier channel");
    p += k, n -= k;
  }
}

/* An HTTP request with the space's headers; the whole answer, NUL-terminated (caller frees).
 * With upgrade, it stops after the headers (the WebSocket follows) and leaves *sock open. */
static char *http(const char *host, int port, const char *path, const char *token,
                  const char *extra, int *sock) {
  int s;
  while ((s = tcp(host, port)) < 0) sleep(1); /* the endpoint may not listen yet */
  char req[1024];
  int n = snprintf(req, sizeof req,
                   "GET %s HTTP/1.1\r\nHost: %s:%d\r\nAuthorization: Bearer %s\r\n"
                   "Rune-Protocol: %d\r\n%s\r\n", path, host, port, token, PROTOCOL, extra);
  send_all(s, req, n);
  size_t size = 1 << 16, got = 0;
  char *buf = malloc(size + 1);
  for (;;) {
    if (got == size) buf = realloc(buf, (size *= 2) + 1);
    ssize_t k = recv(s, buf + got, sock ? 1 : size - got, 0); /* upgrade: not past the headers */
    if (k <= 0) break;
    got += k;
    buf[got] = 0;
    if (sock && got >= 4 && !memcmp(buf + got - 4, "\r\n\r\n", 4)) break;
  }
  buf[got] = 0;
  if (sock) *sock = s;
  else close(s);
  return buf;
}

static int status_of(const char *answer) {
  return strncmp(answer, "HTTP/1.1 ", 9) ? 0 : atoi(answer + 9);
}

/* the value of an HTTP header of the answer (case-insensitive name), or -1 */
static int header_int(const char *answer, const char *name) {
  size_t n = strlen(name);
  for (const char *p = strstr(answer, "\r\n"); p && p[2] != '\r'; p = strstr(p + 2, "\r\n"))
    if (!strncasecmp(p + 2, name, n) && p[2 + n] == ':') return atoi(p + 3 + n);
  return -1;
}

/* A master of another version: both versions in the log, exit 1 (docs/spaces.md). */
static void check_version(const char *answer) {
  int master = header_int(answer, "Rune-Protocol");
  if (master == PROTOCOL || (master < 0 && status_of(answer) < 400)) return;
  const char *body = strstr(answer, "\r\n\r\n");
  fprintf(stderr, "%s: the space speaks space protocol %d, the master %d: %s\n", space, PROTOCOL,
          master, body ? body + 4 : "");
  logj("protocol_mismatch", "\"space_protocol\":%d,\"master_protocol\":%d,\"why\":\"the space "
       "speaks space protocol %d, the master %d\"", PROTOCOL, master, PROTOCOL, master);
  fclose(space_log);
  exit(1);
}

/* -- the barrier's WebSocket ---------------------------------------------------------------- */
static int barrier;

static void ws_send(int opcode, const char *data, size_t n) {
  uint8_t head[14], key[4];
  size_t h = 0;
  head[h++] = 0x80 | opcode;
  if (n < 126) head[h++] = 0x80 | n;
  else if (n < 65536) head[h++] = 0x80 | 126, head[h++] = n >> 8, head[h++] = n & 255;
  else {
    head[h++] = 0x80 | 127;
    for (int i = 7; i >= 0; i--) head[h++] = (uint8_t)((uint64_t)n >> (8 * i));
  }
  if (getrandom(key, 4, 0) != 4) die("getrandom");
  memcpy(head + h, key, 4);
  h += 4;
  char *masked = malloc(n + h);
  memcpy(masked, head, h);
  for (size_t i = 0; i < n; i++) masked[h + i] = data[i] ^ key[i % 4];
  send_all(barrier, masked, n + h);
  free(masked);
}

/* The next text message from the master (caller frees); pings answered, a close ends us. */
static char *ws_recv(void) {
  char *msg = NULL;
  size_t len = 0;
  for (;;) {
    uint8_t h[2];
    recv_all(barrier, h, 2);
    uint64_t n = h[1] & 127;
    if (n == 126) {
      uint8_t e[2];
      recv_all(barrier, e, 2);
      n = e[0] << 8 | e[1];
    } else if (n == 127) {
      uint8_t e[8];
      recv_all(barrier, e, 8);
      n = 0;
      for (int i = 0; i < 8; i++) n = n << 8 | e[i];
    }
    if (h[1] & 0x80 || n > BIG) die("a masked or oversized frame from the master");
    char *data = malloc(n + 1);
    recv_all(barrier, data, n);
    int opcode = h[0] & 15;
    if (opcode == 9) { /* ping */
      ws_send(10, data, n);
      free(data);
      continue;
    }
    if (opcode == 8) { /* close: answer it, and the run is over for us */
      ws_send(8, data, n < 2 ? n : 2);
      die("the master closed the barrier channel");
    }
    if (opcode == 10) { free(data); continue; }
    msg = realloc(msg, len + n + 1);
    memcpy(msg + len, data, n);
    len += n;
    msg[len] = 0;
    free(data);
    if (h[0] & 0x80) return msg;
  }
}

static void arrive(int step) {
  char text[64];
  int n = snprintf(text, sizeof text, "{\"type\":\"arrive\",\"step\":%d,\"report\":null}", step);
  ws_send(1, text, n);
}

/* -- the Map Manager ---------------------------------------------------------------------- */
static int mm;
static char *line_buf;
static size_t line_len, line_size;

/* the next line from the Map Manager, within timeout_ms (NULL: timeout); caller frees */
static char *mm_line(int timeout_ms) {
  for (;;) {
    char *nl = line_len ? memchr(line_buf, '\n', line_len) : NULL;
    if (nl) {
      size_t n = nl - line_buf;
      char *line = malloc(n + 1);
      memcpy(line, line_buf, n);
      line[n] = 0;
      memmove(line_buf, nl + 1, line_len - n - 1);
      line_len -= n + 1;
      return line;
    }
    struct pollfd pfd = {.fd = mm, .events = POLLIN};
    if (poll(&pfd, 1, timeout_ms) <= 0) return NULL;
    if (line_size - line_len < 65536) line_buf = realloc(line_buf, line_size += 1 << 17);
    ssize_t k = recv(mm, line_buf + line_len, line_size - line_len, 0);
    if (k <= 0) return NULL; /* the Map Manager is gone (it stops first at the end) */
    line_len += k;
  }
}

static void mm_send(const char *text) {
  send_all(mm, text, strlen(text));
  send_all(mm, "\n", 1);
}

/* -- the robot ------------------------------------------------------------------------------ */
struct neighbour {
  char id[65], ip[64];
  long seq;
  int live;
};
static struct neighbour peers[MAX_NEIGHBOURS];
static int udp;
static char plan[256];
static int priority;
static double radius;

static struct neighbour *peer(const char *id, int add) {
  struct neighbour *free_slot = NULL;
  for (int i = 0; i < MAX_NEIGHBOURS; i++) {
    if (peers[i].live && !strcmp(peers[i].id, id)) return &peers[i];
    if (!peers[i].live && !free_slot) free_slot = &peers[i];
  }
  if (!add || !free_slot) return NULL;
  memset(free_slot, 0, sizeof *free_slot);
  snprintf(free_slot->id, sizeof free_slot->id, "%s", id);
  free_slot->live = 1;
  return free_slot;
}

/* Table 5.3 to one neighbour, with its own sequence number */
static void tell(struct neighbour *p, int step) {
  char msg[512];
  int n = snprintf(msg, sizeof msg,
                   "{\"kind\":\"application\",\"id\":\"%s\",\"priority\":%d,\"radius\":%g,"
                   "\"trajectory\":%s,\"seq\":%ld,\"step\":%d,\"leaves\":true,"
                   "\"waiting\":false}", space, priority, radius, plan, p->seq++, step);
  struct sockaddr_in to = {.sin_family = AF_INET, .sin_port = htons(APPLICATION_PORT)};
  if (inet_pton(AF_INET, p->ip, &to.sin_addr) == 1)
    sendto(udp, msg, n, 0, (struct sockaddr *)&to, sizeof to);
}

int main(void) {
  const char *url = getenv("RUNE_MASTER_URL"), *token = getenv("RUNE_SPACE_TOKEN");
  const char *name = getenv("RUNE_SPACE"), *dir = getenv("RUNE_LOG_DIR");
  if (!url || !token || !name) {
    fprintf(stderr, "c-robot: RUNE_MASTER_URL, RUNE_SPACE or RUNE_SPACE_TOKEN is not set; "
                    "spaces are started by the rune master\n");
    return 1;
  }
  snprintf(space, sizeof space, "%s", name);
  char path[512], host[256];
  snprintf(path, sizeof path, "%s/%s.jsonl", dir ? dir : "/var/log/rune", space);
  mkdir(dir ? dir : "/var/log/rune", 0755);
  if (!(space_log = fopen(path, "a"))) die("cannot open the log");
  int port;
  if (sscanf(url, "http://%255[^:]:%d", host, &port) != 2) die("RUNE_MASTER_URL is no http URL");

  /* configuration: the directory names the Map Manager's address and ours */
  char *answer = http(host, port, "/v1/spaces/self", token, "Connection: close\r\n", NULL);
  check_version(answer);
  if (status_of(answer) != 200) die("the master refused the configuration request");
  const char *config = strstr(answer, "\r\n\r\n") + 4, *directory = get(config, "directory");
  double protocol;
  if (!get_num(config, "protocol", &protocol) || (int)protocol != PROTOCOL)
    check_version("HTTP/1.1 200 OK\r\nRune-Protocol: 0\r\n\r\n");
  char mm_ip[64] = "", my_ip[64] = "", kind[32], who[65];
  for (int i = 0; directory && item(directory, i); i++) {
    const char *a = item(directory, i);
    if (!get_str(a, "name", who, sizeof who) || !get_str(a, "kind", kind, sizeof kind)) continue;
    if (!strcmp(kind, "map_manager")) get_str(a, "management_ip", mm_ip, sizeof mm_ip);
    if (!strcmp(who, space) && !get_str(a, "experiment_ip", my_ip, sizeof my_ip))
      get_str(a, "management_ip", my_ip, sizeof my_ip);
  }
  free(answer);
  if (!*mm_ip || !*my_ip) die("the directory names no Map Manager, or not this space");

  /* the Map Manager: hello, settings (Table 5.4) */
  for (int tries = 0; (mm = tcp(mm_ip, MANAGEMENT_PORT)) < 0; tries++) {
    if (tries > 600) die("the Map Manager does not listen");
    usleep(200000);
  }
  char hello[128];
  snprintf(hello, sizeof hello, "{\"kind\":\"hello\",\"id\":\"%s\",\"protocol\":%d}", space,
           PROTOCOL);
  mm_send(hello);
  char *settings = mm_line(120000);
  double src[2], dst[2], vmax, prio, their;
  if (!settings || !get_num(settings, "protocol", &their) || (int)their != PROTOCOL ||
      !get_point(settings, "source", src) || !get_point(settings, "destination", dst) ||
      !get_num(settings, "max_velocity", &vmax) || !get_num(settings, "priority", &prio) ||
      !get_num(settings, "radius", &radius))
    die("no settings of protocol 1 from the Map Manager");
  priority = (int)prio;
  logj("settings", "%.*s", (int)strlen(settings) - 2, settings + 1); /* its fields, as sent */
  free(settings);

  /* the experiment network's socket */
  udp = socket(AF_INET, SOCK_DGRAM | SOCK_NONBLOCK, 0);
  struct sockaddr_in me = {.sin_family = AF_INET, .sin_port = htons(APPLICATION_PORT)};
  inet_pton(AF_INET, my_ip, &me.sin_addr);
  if (bind(udp, (struct sockaddr *)&me, sizeof me) < 0) die("cannot bind UDP 7200");

  /* the barrier: a WebSocket, its key checked against the master's accept */
  uint8_t nonce[16], digest[20];
  char key[32], accept_want[32], extra[256], joined[128];
  if (getrandom(nonce, 16, 0) != 16) die("getrandom");
  base64(nonce, 16, key);
  snprintf(joined, sizeof joined, "%s258EAFA5-E914-47DA-95CA-C5AB0DC85B11", key);
  sha1((uint8_t *)joined, strlen(joined), digest);
  base64(digest, 20, accept_want);
  snprintf(extra, sizeof extra, "Upgrade: websocket\r\nConnection: Upgrade\r\n"
           "Sec-WebSocket-Key: %s\r\nSec-WebSocket-Version: 13\r\n", key);
  answer = http(host, port, "/v1/spaces/barrier", token, extra, &barrier);
  check_version(answer);
  const char *got = strcasestr(answer, "\r\nSec-WebSocket-Accept:");
  if (status_of(answer) != 101 || !got) die("the master refused the barrier channel");
  got = ws(got + 23);
  if (strncmp(got, accept_want, strlen(accept_want))) die("a wrong Sec-WebSocket-Accept");
  free(answer);
  fflush(space_log);

  double pos[2] = {src[0], src[1]};
  int arrived = 0, planned = 0;
  arrive(0);
  for (;;) {
    char *msg = ws_recv(), type[16] = "", reason[512] = "";
    double step_d, t;
    get_str(msg, "type", type, sizeof type);
    if (!strcmp(type, "stop")) {
      get_str(msg, "reason", reason, sizeof reason);
      logj("stopped", "\"why\":\"%s\"", reason);
      fclose(space_log);
      return 0;
    }
    if (strcmp(type, "release") || !get_num(msg, "step", &step_d) || !get_num(msg, "t", &t))
      die("not a release from the master");
    free(msg);
    int k = (int)step_d, fresh[MAX_NEIGHBOURS], nfresh = 0;
    /* the frame of step k (older ones skipped); none within 10 s: the Map Manager is gone */
    char *frame = NULL;
    double fk = -1;
    while ((frame = mm_line(10000)) && (!get_num(frame, "step", &fk) || fk < k)) free(frame);
    if (frame) {
      get_point(frame, "gps", pos);
      const char *list = get(frame, "messages");
      for (int i = 0; list && item(list, i); i++) {
        const char *m = item(list, i);
        char mtype[32] = "", id[65] = "", ip[64] = "", event[32] = "";
        get_str(m, "type", mtype, sizeof mtype);
        get_str(m, "id", id, sizeof id);
        struct neighbour *p;
        if (!strcmp(mtype, "detect_neighbourhood") && get_str(m, "ip", ip, sizeof ip) &&
            (p = peer(id, 1))) {
          snprintf(p->ip, sizeof p->ip, "%s", ip);
          fresh[nfresh++] = (int)(p - peers);
        } else if (!strcmp(mtype, "disappear_neighbourhood") && (p = peer(id, 0))) {
          p->live = 0;
        } else if (!strcmp(mtype, "management") && get_str(m, "event", event, sizeof event) &&
                   !strcmp(event, "arrived") && !strcmp(id, space)) {
          arrived = 1;
        }
      }
      free(frame);
    } else {
      logj("frame_missing", "\"step\":%d", k);
    }
    char buf[1 << 12];
    while (recv(udp, buf, sizeof buf, 0) > 0) {
    } /* what the neighbours said: this robot never gives way */
    char report[512];
    if (!planned) { /* straight to the goal at full speed */
      double d = hypot(dst[0] - pos[0], dst[1] - pos[1]);
      snprintf(plan, sizeof plan, "[[%.6f,%.6f,%.6f],[%.6f,%.6f,%.6f]]", t, pos[0], pos[1],
               t + d / vmax, dst[0], dst[1]);
      snprintf(report, sizeof report, "{\"kind\":\"report\",\"id\":\"%s\",\"step\":%d,"
               "\"trajectory\":%s}", space, k, plan);
    } else {
      snprintf(report, sizeof report, "{\"kind\":\"report\",\"id\":\"%s\",\"step\":%d}", space,
               k);
    }
    if (!arrived) {
      for (int i = 0; i < MAX_NEIGHBOURS; i++) {
        int is_fresh = 0;
        for (int j = 0; j < nfresh; j++) is_fresh |= fresh[j] == i;
        if (peers[i].live && (!planned || k % REFRESH_STEPS == 0 || is_fresh)) tell(&peers[i], k);
      }
    }
    planned = 1;
    mm_send(report);
    logj("step", "\"step\":%d,\"t\":%g,\"position\":[%.6f,%.6f],\"state\":\"%s\"", k, t, pos[0],
         pos[1], arrived ? "arrived" : "moving");
    if (k % 4 == 0) fflush(space_log);
    arrive(k + 1);
  }
}
