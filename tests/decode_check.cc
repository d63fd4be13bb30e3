// decode-check: feed byte strings to every generated C++ decoder (tests/test_decoders.py).
//
//   build/decode-check --list                 # the types it was built with, one per line
//   build/decode-check < records > results    # records: name NUL, u32 big-endian length, bytes
//
// For each record it decodes the bytes as the named type through decode() (fingerprint checked) and
// through _decodeNoHash() (no fingerprint: every byte reaches the field decoders), and prints
// "<decode() rc> <_decodeNoHash() rc>". An exception (e.g. std::bad_alloc, std::length_error) is not
// caught: it ends the program, and the test fails. At the end it prints the peak resident set size
// growth on stderr: "peak_rss_growth_kb N".
#include <sys/resource.h>

#include <cstdio>
#include <cstring>
#include <iostream>
#include <string>
#include <vector>

#include "resteer/all_types.h"

using namespace resteer;

static long peak_rss_kb() {
  rusage u{};
  getrusage(RUSAGE_SELF, &u);
  return u.ru_maxrss;
}

template <class T>
static void run(const std::vector<unsigned char>& b) {
  const int n = int(b.size());
  T a, c;
  int rc1 = a.decode(b.data(), 0, n);
  int rc2 = c._decodeNoHash(b.data(), 0, n);
  std::printf("%d %d\n", rc1, rc2);
}

int main(int argc, char** argv) {
  if (argc == 2 && std::strcmp(argv[1], "--list") == 0) {
#define LIST(t) std::printf("%s\n", #t);
    RESTEER_LCM_TYPES(LIST)
    return 0;
  }
  if (argc != 1) {
    std::fprintf(stderr, "usage: decode-check [--list] < records\n");
    return 2;
  }
  const long rss0 = peak_rss_kb();
  std::string name;
  int ch;
  while ((ch = std::getchar()) != EOF) {
    if (ch != 0) {
      name.push_back(char(ch));
      continue;
    }
    unsigned char len_be[4];
    if (std::fread(len_be, 1, 4, stdin) != 4) break;
    const uint32_t len = uint32_t(len_be[0]) << 24 | uint32_t(len_be[1]) << 16 | uint32_t(len_be[2]) << 8 | len_be[3];
    std::vector<unsigned char> b(len);
    if (len && std::fread(b.data(), 1, len, stdin) != len) break;
    bool known = false;
#define RUN(t) if (name == #t) { run<t>(b); known = true; }
    RESTEER_LCM_TYPES(RUN)
    if (!known) {
      std::fprintf(stderr, "error: unknown type %s\n", name.c_str());
      return 1;
    }
    name.clear();
  }
  std::fflush(stdout);
  std::fprintf(stderr, "peak_rss_growth_kb %ld\n", peak_rss_kb() - rss0);
  return 0;
}
