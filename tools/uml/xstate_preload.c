/*
 * xstate_preload.c: an LD_PRELOAD library for the User-mode Linux kernel process
 * (/usr/bin/linux.uml) that makes it keep each guest task's *full* x86 register state.
 *
 * Why (docs/vcan.md, "The register-state library"): UML 6.1 keeps a guest task's FPU and
 * vector registers in a fixed buffer in the task's thread struct (regs->fp: 2696 bytes in
 * Debian's 6.1um4 build, measured: x87, SSE, AVX, the AVX-512 opmask and zmm state, PKRU)
 * and moves them between that buffer and the host process that runs the task with
 *
 *     ptrace(PTRACE_GETREGSET, pid, NT_X86_XSTATE, &{buf, 2696})   after every stop,
 *     ptrace(PTRACE_SETREGSET, pid, NT_X86_XSTATE, &{buf, 2696})   before every resume
 *
 * (arch/x86/um/os-Linux/registers.c: save_fp_registers, restore_fp_registers). On a CPU
 * with AMX the host's XSAVE area is larger (11008 bytes here: TILECFG and TILEDATA follow),
 * and the host kernel refuses a PTRACE_SETREGSET of NT_X86_XSTATE that is not the full area
 * with EFAULT: stock UML dies at its first user process with "userspace - ptrace set fp regs
 * failed, errno = 14".
 *
 * What this library does: it wraps ptrace() and, for NT_X86_XSTATE with a buffer shorter
 * than the host's full area, keeps a full-size shadow copy per UML buffer, i.e. per guest
 * task (threads of one guest process share one host process, and UML switches between them
 * by writing the next one's registers):
 *
 *   PTRACE_GETREGSET, short: read the full area into the buffer's shadow, hand UML the
 *                            first iov_len bytes (as the kernel would).
 *   PTRACE_SETREGSET, short: copy UML's iov_len bytes over the start of the shadow (UML may
 *                            have changed them: exec, fork, signal frames, guest ptrace) and
 *                            write the full area. A buffer with no shadow yet (a new task)
 *                            takes the rest from the host process's present state.
 *
 * Every other ptrace call goes unchanged to glibc's ptrace (dlsym RTLD_NEXT). UML calls
 * ptrace from one host thread (its kernel threads are not host threads), so there is no lock.
 *
 * Known limit: a guest signal frame holds UML's bytes only, as it does without this library;
 * whatever lies beyond them (the AMX state, which guest programs cannot enable: UML does not
 * implement arch_prctl(ARCH_REQ_XCOMP_PERM)) is not saved across a guest signal handler.
 *
 * For the tool's own test only: UML_XSTATE_MODE=truncate keeps the first 832 bytes
 * (sizeof(struct _xstate): x87, SSE, the XSAVE header, the AVX upper halves) and writes
 * zeros after them, as a UML that kept no AVX-512 state would: the opmask registers and the
 * zmm state beyond AVX are lost at every system call, page fault and timer tick. The
 * register-state check of tools/vcan_uml.py must fail on it, on a CPU whose area fits UML's
 * buffer too (set_truncated). Built by tools/vcan_uml.py:
 * gcc -O2 -shared -fPIC -o xstate_preload.so xstate_preload.c -ldl.
 */
#define _GNU_SOURCE
#include <dlfcn.h>
#include <elf.h>
#include <errno.h>
#include <stdarg.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/mman.h>
#include <sys/ptrace.h>
#include <sys/syscall.h>
#include <sys/types.h>
#include <sys/uio.h>
#include <unistd.h>

#ifndef NT_X86_XSTATE
#define NT_X86_XSTATE 0x202
#endif

#define LEGACY_AVX_BYTES 832 /* sizeof(struct _xstate): x87, SSE, header, AVX upper halves */
#define PROBE_BYTES (64 * 1024) /* larger than any XSAVE area so far (AMX: 11008) */
#define SLOTS 16384             /* distinct task buffers; UML's slab reuses addresses */

struct shadow {
    const void *key; /* UML's buffer (the task's thread struct) */
    unsigned char *state;
};

static struct shadow table[SLOTS];
static size_t used_slots;
static size_t full_bytes; /* the host's NT_X86_XSTATE size, learnt at the first call */
static int truncate_mode = -1;

typedef long (*ptrace_fn)(enum __ptrace_request, pid_t, void *, void *);

static void die(const char *what) {
    /* stderr of the UML process: the tool shows it when the boot fails */
    fprintf(stderr, "xstate_preload: %s\n", what);
    abort();
}

static long regset(enum __ptrace_request req, pid_t pid, void *buf, size_t len,
                   size_t *got) {
    struct iovec iov = {buf, len};
    long r = syscall(SYS_ptrace, req, pid, (void *)(uintptr_t)NT_X86_XSTATE, &iov);
    if (got != NULL)
        *got = iov.iov_len;
    return r;
}

static void *area(size_t bytes) {
    void *p = mmap(NULL, bytes, PROT_READ | PROT_WRITE, MAP_PRIVATE | MAP_ANONYMOUS, -1, 0);
    if (p == MAP_FAILED)
        die("mmap for a register shadow failed");
    return p;
}

/* The host's full size, from a read into a buffer larger than any XSAVE area. */
static int learn_size(pid_t pid) {
    if (full_bytes != 0)
        return 0;
    void *probe = area(PROBE_BYTES);
    size_t got = 0;
    long r = regset(PTRACE_GETREGSET, pid, probe, PROBE_BYTES, &got);
    int saved = errno;
    munmap(probe, PROBE_BYTES);
    if (r < 0) {
        errno = saved;
        return -1;
    }
    full_bytes = got;
    const char *mode = getenv("UML_XSTATE_MODE");
    truncate_mode = mode != NULL && strcmp(mode, "truncate") == 0;
    return 0;
}

static struct shadow *lookup(const void *key, int create) {
    size_t h = ((uintptr_t)key >> 4) * 0x9E3779B97F4A7C15ull;
    for (size_t i = 0; i < SLOTS; i++) {
        struct shadow *s = &table[(h + i) % SLOTS];
        if (s->key == key)
            return s;
        if (s->key == NULL) {
            if (!create)
                return NULL;
            if (++used_slots > SLOTS * 3 / 4)
                die("more than 12288 task register buffers; raise SLOTS");
            s->key = key;
            s->state = area(full_bytes);
            return s;
        }
    }
    die("register shadow table full");
    return NULL;
}

/* Truncate mode's loss: zeros after the first 832 bytes, as a UML without AVX-512 state. */
static void drop_beyond_avx(unsigned char *state, size_t bytes) {
    if (bytes > LEGACY_AVX_BYTES)
        memset(state + LEGACY_AVX_BYTES, 0, bytes - LEGACY_AVX_BYTES);
}

static long get_short(pid_t pid, struct iovec *iov) {
    struct shadow *s = lookup(iov->iov_base, 1);
    size_t got = 0;
    long r = regset(PTRACE_GETREGSET, pid, s->state, full_bytes, &got);
    if (r < 0)
        return r;
    size_t n = iov->iov_len < got ? iov->iov_len : got;
    memcpy(iov->iov_base, s->state, n);
    iov->iov_len = n;
    return r;
}

static long set_short(pid_t pid, const struct iovec *iov) {
    struct shadow *s = lookup(iov->iov_base, 0);
    if (s == NULL) { /* a task UML never read: start from the host process's state */
        s = lookup(iov->iov_base, 1);
        long r = regset(PTRACE_GETREGSET, pid, s->state, full_bytes, NULL);
        if (r < 0)
            return r;
    }
    memcpy(s->state, iov->iov_base, iov->iov_len);
    if (truncate_mode)
        drop_beyond_avx(s->state, full_bytes);
    return regset(PTRACE_SETREGSET, pid, s->state, full_bytes, NULL);
}

/* Truncate mode where the host's area fits UML's buffer (a CPU without AMX: UML passes the
 * full area and the short path above never runs): the same loss, on the full write. */
static long set_truncated(pid_t pid, const struct iovec *iov) {
    static unsigned char *copy;
    if (copy == NULL)
        copy = area(PROBE_BYTES);
    size_t n = iov->iov_len < PROBE_BYTES ? iov->iov_len : PROBE_BYTES;
    memcpy(copy, iov->iov_base, n);
    drop_beyond_avx(copy, n);
    return regset(PTRACE_SETREGSET, pid, copy, n, NULL);
}

long ptrace(enum __ptrace_request req, ...) {
    static ptrace_fn real;
    va_list ap;
    va_start(ap, req);
    pid_t pid = va_arg(ap, pid_t);
    void *addr = va_arg(ap, void *);
    void *data = va_arg(ap, void *);
    va_end(ap);

    if ((req == PTRACE_GETREGSET || req == PTRACE_SETREGSET) &&
        (uintptr_t)addr == NT_X86_XSTATE && data != NULL) {
        struct iovec *iov = data;
        if (learn_size(pid) < 0)
            return -1;
        if (iov->iov_len < full_bytes)
            return req == PTRACE_GETREGSET ? get_short(pid, iov) : set_short(pid, iov);
        if (req == PTRACE_SETREGSET && truncate_mode && iov->iov_len > LEGACY_AVX_BYTES)
            return set_truncated(pid, iov);
    }
    if (real == NULL) {
        real = (ptrace_fn)dlsym(RTLD_NEXT, "ptrace");
        if (real == NULL)
            die("dlsym(RTLD_NEXT, \"ptrace\") found no ptrace");
    }
    return real(req, pid, addr, data);
}
