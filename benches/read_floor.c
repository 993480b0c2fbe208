/* The cost of one pass over an uncompressed LAS file from the page cache, two ways: read(2) into
 * a 128 KiB buffer (what damwatch's reader does), and mmap(2) of 4 MiB windows (what a mapped
 * reader would do). Both decode X, Y, Z of every record to f64 and sum them, so the difference
 * is the kernel's copy. See benches/read_floor.sh.
 *
 * Usage: read_floor FILE.las ROUNDS */
#include <fcntl.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/mman.h>
#include <sys/stat.h>
#include <time.h>
#include <unistd.h>

static double cpu_s(void) {
    struct timespec t;
    clock_gettime(CLOCK_PROCESS_CPUTIME_ID, &t);
    return t.tv_sec + t.tv_nsec * 1e-9;
}

/* Sums the coordinates of `k` records of `rl` bytes at `p`. */
static void decode(const unsigned char *p, size_t k, size_t rl, double s[3]) {
    for (size_t i = 0; i < k; i++) {
        int32_t v[3];
        memcpy(v, p + i * rl, 12);
        s[0] += v[0] * 0.001;
        s[1] += v[1] * 0.001;
        s[2] += v[2] * 0.001;
    }
}

int main(int argc, char **argv) {
    if (argc != 3) {
        fprintf(stderr, "usage: %s FILE.las ROUNDS\n", argv[0]);
        return 2;
    }
    int fd = open(argv[1], O_RDONLY);
    struct stat st;
    if (fd < 0 || fstat(fd, &st) != 0) {
        perror(argv[1]);
        return 1;
    }
    uint32_t off = 0;
    uint16_t rl = 0;
    if (pread(fd, &off, 4, 96) != 4 || pread(fd, &rl, 2, 105) != 2 || rl < 12 ||
        off >= (uint64_t)st.st_size) {
        fprintf(stderr, "%s: not an uncompressed LAS file\n", argv[1]);
        return 1;
    }
    size_t n = (st.st_size - off) / rl;
    int rounds = atoi(argv[2]);
    const size_t buf_bytes = 128 << 10, win_bytes = 4 << 20, page = 4096;
    unsigned char *buf = malloc(buf_bytes);
    for (int r = 0; r < rounds; r++) {
        double s[3] = {0, 0, 0}, t[3] = {0, 0, 0};
        double c0 = cpu_s();
        size_t recs = buf_bytes / rl;
        for (size_t done = 0; done < n;) {
            size_t k = n - done < recs ? n - done : recs;
            if (pread(fd, buf, k * rl, off + done * rl) != (ssize_t)(k * rl)) {
                fprintf(stderr, "short read\n");
                return 1;
            }
            decode(buf, k, rl, s);
            done += k;
        }
        double c1 = cpu_s();
        recs = win_bytes / rl;
        for (size_t done = 0; done < n;) {
            size_t k = n - done < recs ? n - done : recs;
            off_t at = off + done * rl, base = at & ~(off_t)(page - 1);
            size_t len = (size_t)(at - base) + k * rl;
            unsigned char *m = mmap(NULL, len, PROT_READ, MAP_PRIVATE, fd, base);
            if (m == MAP_FAILED) {
                perror("mmap");
                return 1;
            }
            decode(m + (at - base), k, rl, t);
            munmap(m, len);
            done += k;
        }
        double c2 = cpu_s();
        if (s[0] != t[0] || s[1] != t[1] || s[2] != t[2]) {
            fprintf(stderr, "the two passes disagree\n");
            return 1;
        }
        printf("round %d: %zu points, read(2) %.4f s CPU, mmap(2) %.4f s CPU, ratio %.2f\n", r + 1, n,
               c1 - c0, c2 - c1, (c1 - c0) / (c2 - c1));
    }
    free(buf);
    return 0;
}
