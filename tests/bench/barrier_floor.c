/* The barrier's hardware floor: ``bench_barrier.py --native``.
 *
 * The same round as the benchmark (one TCP connection per space on 127.0.0.1, one small message
 * each way per step, a round is the time from the release of barrier k until every space has
 * arrived at k+1), with no Python, no WebSocket framing and no JSON on either side: a master on
 * epoll and N forked spaces that write 16 bytes and read 16. What is left is the kernel's and
 * the scheduler's cost of N processes, the least any barrier of this shape can take here.
 *
 * With a third argument, each space is that command instead (run by /bin/sh with the master's
 * port appended): ``barrier_floor_space.py`` is the least a Python space can be.
 *
 * Usage: barrier_floor SPACES STEPS [SPACE_COMMAND];
 * prints "p50_ms=<x> p99_ms=<y> master_cpu_ms=<z> spaces_cpu_ms=<w>" (CPU per round).
 */
#define _GNU_SOURCE
#include <arpa/inet.h>
#include <netinet/in.h>
#include <netinet/tcp.h>
#include <signal.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/epoll.h>
#include <sys/resource.h>
#include <sys/socket.h>
#include <sys/wait.h>
#include <time.h>
#include <unistd.h>

#define MSG 16

static double now_s(void) {
  struct timespec ts;
  clock_gettime(CLOCK_MONOTONIC, &ts);
  return ts.tv_sec + ts.tv_nsec * 1e-9;
}

static int cmp(const void *a, const void *b) {
  double x = *(const double *)a, y = *(const double *)b;
  return (x > y) - (x < y);
}

static void die(const char *what) {
  perror(what);
  exit(1);
}

static void space(int port) {
  int s = socket(AF_INET, SOCK_STREAM, 0), one = 1;
  struct sockaddr_in a = {.sin_family = AF_INET, .sin_port = htons(port)};
  a.sin_addr.s_addr = htonl(INADDR_LOOPBACK);
  if (connect(s, (struct sockaddr *)&a, sizeof a) < 0) die("connect");
  setsockopt(s, IPPROTO_TCP, TCP_NODELAY, &one, sizeof one);
  char buf[MSG] = "arrive";
  for (;;) {
    if (write(s, buf, MSG) != MSG) exit(0);
    ssize_t got = 0;
    while (got < MSG) {
      ssize_t n = read(s, buf + got, MSG - got);
      if (n <= 0) exit(0);
      got += n;
    }
    if (buf[0] == 's') exit(0); /* "stop" */
  }
}

int main(int argc, char **argv) {
  int n = argc > 1 ? atoi(argv[1]) : 111, steps = argc > 2 ? atoi(argv[2]) : 400, one = 1;
  if (n < 1 || n > 4096 || steps < 1) {
    fprintf(stderr, "usage: barrier_floor SPACES(1-4096) STEPS [SPACE_COMMAND]\n");
    return 2;
  }
  int lsn = socket(AF_INET, SOCK_STREAM, 0);
  struct sockaddr_in a = {.sin_family = AF_INET};
  a.sin_addr.s_addr = htonl(INADDR_LOOPBACK);
  socklen_t len = sizeof a;
  if (bind(lsn, (struct sockaddr *)&a, sizeof a) < 0 || listen(lsn, 1024) < 0) die("listen");
  getsockname(lsn, (struct sockaddr *)&a, &len);
  for (int i = 0; i < n; i++)
    if (fork() == 0) {
      close(lsn);
      if (argc > 3) {
        char cmd[4096];
        snprintf(cmd, sizeof cmd, "%s %d", argv[3], ntohs(a.sin_port));
        execl("/bin/sh", "sh", "-c", cmd, (char *)NULL);
        die("exec");
      }
      space(ntohs(a.sin_port));
    }
  int *fd = calloc(n, sizeof *fd), ep = epoll_create1(0);
  for (int i = 0; i < n; i++) {
    if ((fd[i] = accept(lsn, NULL, NULL)) < 0) die("accept");
    setsockopt(fd[i], IPPROTO_TCP, TCP_NODELAY, &one, sizeof one);
    struct epoll_event ev = {.events = EPOLLIN, .data.u32 = i};
    epoll_ctl(ep, EPOLL_CTL_ADD, fd[i], &ev);
  }
  double *rounds = calloc(steps, sizeof *rounds), released = 0;
  struct epoll_event evs[1024];
  char buf[MSG] = "release";
  struct rusage r0, r1;
  getrusage(RUSAGE_SELF, &r0);
  for (int k = 0; k <= steps; k++) {
    for (int arrived = 0; arrived < n;) {
      int m = epoll_wait(ep, evs, 1024, 30000);
      if (m <= 0) die("epoll_wait");
      for (int j = 0; j < m; j++) {
        char in[MSG * 4];
        ssize_t got = read(fd[evs[j].data.u32], in, sizeof in);
        if (got <= 0) die("read");
        arrived += (int)(got / MSG);
      }
    }
    if (k > 0) rounds[k - 1] = now_s() - released;
    released = now_s();
    if (k == steps) buf[0] = 's';
    for (int i = 0; i < n; i++)
      if (write(fd[i], buf, MSG) != MSG) die("write");
  }
  getrusage(RUSAGE_SELF, &r1);
  double cpu = (r1.ru_utime.tv_sec - r0.ru_utime.tv_sec + r1.ru_stime.tv_sec -
                r0.ru_stime.tv_sec) +
               (r1.ru_utime.tv_usec - r0.ru_utime.tv_usec + r1.ru_stime.tv_usec -
                r0.ru_stime.tv_usec) * 1e-6;
  while (wait(NULL) > 0) {
  }
  struct rusage rc;
  getrusage(RUSAGE_CHILDREN, &rc); /* the spaces' start-up counts too: an upper bound */
  double spaces = rc.ru_utime.tv_sec + rc.ru_stime.tv_sec +
                  (rc.ru_utime.tv_usec + rc.ru_stime.tv_usec) * 1e-6;
  qsort(rounds, steps, sizeof *rounds, cmp);
  printf("p50_ms=%.2f p99_ms=%.2f master_cpu_ms=%.2f spaces_cpu_ms=%.2f\n",
         rounds[steps / 2] * 1e3, rounds[(int)(steps * 0.99)] * 1e3, cpu / (steps + 1) * 1e3,
         spaces / (steps + 1) * 1e3);
  return 0;
}
