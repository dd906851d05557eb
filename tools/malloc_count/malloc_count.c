/* LD_PRELOAD counter of C heap allocations (malloc, calloc, realloc, posix_memalign,
 * aligned_alloc, memalign): what the Rust counting allocator cannot see (OpenCV's C++ `new`
 * and `cv::fastMalloc`). Rust's own allocations go through malloc too and are counted here
 * as well. SIGUSR2 writes "allocs=N bytes=M" to stderr (async-signal-safe), so two snapshots
 * taken some frames apart give the steady-state allocations per frame. The daemons' allocation
 * window (ipc_types::alloc) finds malloc_count_thread_allocs() with dlsym and reports the
 * calling thread's count over its window (`c_heap_allocations`), which tests/zero_alloc.rs
 * asserts on. Measurement tool for docs/BENCHMARKS.md; not part of the product.
 *
 *   cc -O2 -shared -fPIC -o target/malloc_count.so tools/malloc_count/malloc_count.c
 *   LD_PRELOAD=$PWD/target/malloc_count.so vs-camera run ...;  kill -USR2 <pid>
 */
#include <errno.h>
#include <signal.h>
#include <stddef.h>
#include <stdint.h>
#include <unistd.h>

extern void *__libc_malloc(size_t);
extern void *__libc_calloc(size_t, size_t);
extern void *__libc_realloc(void *, size_t);
extern void *__libc_memalign(size_t, size_t);

static uint64_t allocs, bytes;
/* Initial-exec: a preloaded library's TLS is in the static block, so reading it inside malloc
 * never calls __tls_get_addr (which may itself allocate). */
static __thread uint64_t thread_allocs __attribute__((tls_model("initial-exec")));

static inline void count(size_t n) {
    __atomic_add_fetch(&allocs, 1, __ATOMIC_RELAXED);
    __atomic_add_fetch(&bytes, n, __ATOMIC_RELAXED);
    thread_allocs++;
}

/* Allocations so far by the calling thread (Rust's included: they go through malloc too). */
uint64_t malloc_count_thread_allocs(void) { return thread_allocs; }

void *malloc(size_t n) { count(n); return __libc_malloc(n); }
void *calloc(size_t a, size_t b) { count(a * b); return __libc_calloc(a, b); }
void *realloc(void *p, size_t n) { count(n); return __libc_realloc(p, n); }
void *memalign(size_t a, size_t n) { count(n); return __libc_memalign(a, n); }
void *aligned_alloc(size_t a, size_t n) { count(n); return __libc_memalign(a, n); }
int posix_memalign(void **out, size_t a, size_t n) {
    count(n);
    void *p = __libc_memalign(a, n);
    if (!p) return ENOMEM;
    *out = p;
    return 0;
}

static char *put(char *s, const char *t) { while (*t) *s++ = *t++; return s; }
static char *num(char *s, uint64_t v) {
    char d[24]; int n = 0;
    do { d[n++] = (char)('0' + v % 10); v /= 10; } while (v);
    while (n) *s++ = d[--n];
    return s;
}

static void snapshot(int sig) {
    (void)sig;
    char line[96], *s = line;
    s = put(s, "malloc_count: allocs=");
    s = num(s, __atomic_load_n(&allocs, __ATOMIC_RELAXED));
    s = put(s, " bytes=");
    s = num(s, __atomic_load_n(&bytes, __ATOMIC_RELAXED));
    *s++ = '\n';
    (void)!write(2, line, (size_t)(s - line));
}

__attribute__((constructor)) static void init(void) {
    struct sigaction sa = {0};
    sa.sa_handler = snapshot;
    sa.sa_flags = SA_RESTART;
    sigaction(SIGUSR2, &sa, 0);
}
