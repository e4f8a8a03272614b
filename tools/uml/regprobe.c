/*
 * regprobe.c: do the AVX-512 registers of a task survive the kernel? Run inside UML by
 * tools/vcan_uml.py before the command (docs/vcan.md, "The register-state check").
 *
 * Two threads of one process each fill zmm0-31 and the opmask registers k1-k7 with a
 * pattern of their own, make 2000 sched_yield system calls in one asm block (the compiler
 * cannot spill or reuse a register in between), and compare what the registers hold after
 * with what went in. On UML's one CPU every yield switches between the two threads, which
 * share one host process: each switch is a PTRACE_SETREGSET of the other thread's saved
 * state, so this tests both that the state beyond x87/SSE/AVX is written back and that it is
 * kept per task. Prints one line; exit 0 when every register of both threads is intact, 1
 * otherwise, 2 when the probe could not run.
 *
 * The comparison and the report run on SSE alone (SSE_ONLY) and without libc's string
 * functions: where the state beyond AVX is lost (the tool's own test, --xstate truncate),
 * what glibc picks on an AVX-512 CPU (its EVEX memcmp, the strchrnul inside printf, which
 * use ymm16-31 and the opmasks) loses it too: on an AMD EPYC of family 26 (AVX-512)
 * printf wrote its format's "%d" unformatted in 20 runs of 20 (2026-12-24; the Xeons before
 * printed the numbers). x87/SSE state is kept in every mode.
 *
 * Built by tools/vcan_uml.py: cc -O2 -mavx512f -pthread -o regprobe regprobe.c
 */
#include <pthread.h>
#include <stdint.h>
#include <stdio.h>
#include <string.h>
#include <unistd.h>

#define SSE_ONLY \
    __attribute__((noinline, target("no-avx"), optimize("no-tree-vectorize", \
                                                         "no-tree-loop-distribute-patterns")))

#define YIELDS 2000
#define SYS_SCHED_YIELD 24

struct regs {
    uint64_t zmm[32][8] __attribute__((aligned(64)));
    uint64_t k[8];
};

struct job {
    uint64_t seed;
    struct regs in, out;
    int bad_zmm, bad_k;
};

#define LOAD(n) "vmovdqu64 " #n "*64(%[in]), %%zmm" #n "\n\t"
#define STORE(n) "vmovdqu64 %%zmm" #n ", " #n "*64(%[out])\n\t"
#define KLOAD(n) "kmovq " #n "*8(%[kin]), %%k" #n "\n\t"
#define KSTORE(n) "kmovq %%k" #n ", " #n "*8(%[kout])\n\t"
#define EACH8(M, b) M(b##0) M(b##1) M(b##2) M(b##3) M(b##4) M(b##5) M(b##6) M(b##7)
#define ALL32(M) M(0) M(1) M(2) M(3) M(4) M(5) M(6) M(7) M(8) M(9) \
    M(10) M(11) M(12) M(13) M(14) M(15) M(16) M(17) M(18) M(19) M(20) M(21) M(22) M(23) \
    M(24) M(25) M(26) M(27) M(28) M(29) M(30) M(31)
#define K7(M) M(1) M(2) M(3) M(4) M(5) M(6) M(7)

/* How many of zmm0-31 and of k1-k7 came back other than they went in. */
SSE_ONLY static void count_changed(struct job *j) {
    for (int r = 0; r < 32; r++) {
        int changed = 0;
        for (int w = 0; w < 8; w++)
            changed |= j->in.zmm[r][w] != j->out.zmm[r][w];
        j->bad_zmm += changed;
    }
    for (int r = 1; r < 8; r++)
        j->bad_k += j->in.k[r] != j->out.k[r];
}

/* Appends text, or a non-negative number, at *at; returns the new end. */
SSE_ONLY static char *put_text(char *at, const char *text) {
    while (*text)
        *at++ = *text++;
    return at;
}

SSE_ONLY static char *put_int(char *at, int value) {
    char digits[12];
    int n = 0;
    do
        digits[n++] = (char)('0' + value % 10);
    while ((value /= 10) > 0 && n < 11);
    while (n > 0)
        *at++ = digits[--n];
    return at;
}

/* The one line, e.g. "regprobe: 2 threads x 2000 system calls: zmm0-31 changed in 0 and 0,
 * k1-k7 changed in 0 and 0", written with write(2). */
SSE_ONLY static void report(const struct job *jobs) {
    char line[160];
    char *at = put_text(line, "regprobe: 2 threads x ");
    at = put_int(at, YIELDS);
    at = put_text(at, " system calls: zmm0-31 changed in ");
    at = put_int(at, jobs[0].bad_zmm);
    at = put_text(at, " and ");
    at = put_int(at, jobs[1].bad_zmm);
    at = put_text(at, ", k1-k7 changed in ");
    at = put_int(at, jobs[0].bad_k);
    at = put_text(at, " and ");
    at = put_int(at, jobs[1].bad_k);
    *at++ = '\n';
    for (char *from = line; from < at;) {
        ssize_t n = write(1, from, (size_t)(at - from));
        if (n <= 0)
            break;
        from += n;
    }
}

static void *run(void *arg) {
    struct job *j = arg;
    uint64_t x = j->seed;
    for (int r = 0; r < 32; r++)
        for (int w = 0; w < 8; w++)
            j->in.zmm[r][w] = (x = x * 6364136223846793005ull + 1442695040888963407ull);
    for (int r = 0; r < 8; r++)
        j->in.k[r] = (x = x * 6364136223846793005ull + 1442695040888963407ull);
    memset(&j->out, 0, sizeof j->out);
    __asm__ volatile(
        ALL32(LOAD) K7(KLOAD)
        "mov %[n], %%r12\n\t"
        "1:\n\t"
        "mov %[nr], %%eax\n\t"
        "syscall\n\t"
        "dec %%r12\n\t"
        "jnz 1b\n\t"
        ALL32(STORE) K7(KSTORE)
        :
        : [in] "r"(j->in.zmm), [out] "r"(j->out.zmm), [kin] "r"(j->in.k),
          [kout] "r"(j->out.k), [n] "i"(YIELDS), [nr] "i"(SYS_SCHED_YIELD)
        : "rax", "rcx", "r11", "r12", "memory", "cc",
          "xmm0", "xmm1", "xmm2", "xmm3", "xmm4", "xmm5", "xmm6", "xmm7",
          "xmm8", "xmm9", "xmm10", "xmm11", "xmm12", "xmm13", "xmm14", "xmm15",
          "xmm16", "xmm17", "xmm18", "xmm19", "xmm20", "xmm21", "xmm22", "xmm23",
          "xmm24", "xmm25", "xmm26", "xmm27", "xmm28", "xmm29", "xmm30", "xmm31",
          "k1", "k2", "k3", "k4", "k5", "k6", "k7");
    count_changed(j);
    return NULL;
}

int main(void) {
    if (!__builtin_cpu_supports("avx512f")) {
        printf("regprobe: no AVX-512 on this CPU, nothing beyond AVX to check\n");
        return 0;
    }
    static struct job jobs[2] = {{.seed = 17}, {.seed = 4242}};
    pthread_t t[2];
    for (int i = 0; i < 2; i++)
        if (pthread_create(&t[i], NULL, run, &jobs[i]) != 0) {
            printf("regprobe: pthread_create failed\n");
            return 2;
        }
    for (int i = 0; i < 2; i++)
        pthread_join(t[i], NULL);
    int bad = 0;
    for (int i = 0; i < 2; i++)
        bad += jobs[i].bad_zmm + jobs[i].bad_k;
    report(jobs);
    return bad ? 1 : 0;
}
