//! Heap-allocation accounting for the daemons' steady-state loops.
//!
//! Each daemon binary installs [`CountingAlloc`] as its global allocator (a thread-local add
//! per allocation on top of the system allocator) and feeds an [`AllocWindow`] once per loop
//! cycle, from the loop's thread: a window counts what that thread allocates. After a warm-up (start-up, first connections, log buffers growing to size) every
//! allocation counts (for `--alloc-cycles N` cycles, else until exit: the last cycles then
//! include the teardown, where iceoryx2 allocates as peers leave); the daemon logs the result
//! at exit and, with `--alloc-report FILE`, writes it as JSON, which the zero-allocation test
//! asserts on.
//!
//! Rust's allocator is counted here; memory a C/C++ library (OpenCV) takes from `malloc`
//! directly is not. To see that too, run the daemon with the LD_PRELOAD counter
//! `tools/malloc_count` (which counts every `malloc` of the thread, Rust's included): the window
//! finds it with `dlsym` and reports its count over the same cycles as
//! [`AllocReport::c_heap_allocations`].
//!
//! iceoryx2 0.10 allocates one small reference-counted block (48 bytes) for every sample a
//! publisher loans, so `send_copy` is not allocation-free (upstream iceoryx2 issue #101, "Rc
//! with custom allocator"). [`crate::ipc::Sender::send`] attributes what happens inside it to
//! [`AllocReport::in_publish`]; everything else the loop does is [`AllocReport::other`].
#![allow(unsafe_code)] // FFI or allocator: each block has its SAFETY comment

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;
use std::path::Path;

use serde::{Deserialize, Serialize};

// Per thread, so a loop's window sees only what its own thread allocates: another thread of
// the process (a test harness's, a library's) cannot make a clean loop look dirty. The
// daemons' loops are single-threaded, so their windows see every allocation of the loop.
// No destructors (const-initialized `Cell`s), so they are usable at any point of a thread's
// life, also inside the allocator while the thread is being torn down.
thread_local! {
    static ALLOCATIONS: Cell<u64> = const { Cell::new(0) };
    static BYTES: Cell<u64> = const { Cell::new(0) };
    static IN_PUBLISH: Cell<u64> = const { Cell::new(0) };
    static PUBLISHED: Cell<u64> = const { Cell::new(0) };
}

#[inline]
fn add(counter: &'static std::thread::LocalKey<Cell<u64>>, n: u64) {
    // `try_with`: after a thread's locals are gone (never for these, but cheap) do not panic.
    let _ = counter.try_with(|c| c.set(c.get().wrapping_add(n)));
}

#[inline]
fn get(counter: &'static std::thread::LocalKey<Cell<u64>>) -> u64 {
    counter.try_with(Cell::get).unwrap_or(0)
}

#[inline]
fn count(size: usize) {
    add(&ALLOCATIONS, 1);
    add(&BYTES, size as u64);
}

/// The system allocator, counting allocations and reallocations (frees are not counted).
pub struct CountingAlloc;

// SAFETY: every call is forwarded unchanged to `System`; the counters have no effect on memory.
unsafe impl GlobalAlloc for CountingAlloc {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        count(layout.size());
        // SAFETY: forwarded with the caller's layout.
        unsafe { System.alloc(layout) }
    }

    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        count(layout.size());
        // SAFETY: forwarded with the caller's layout.
        unsafe { System.alloc_zeroed(layout) }
    }

    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        // SAFETY: `ptr` came from this allocator (that is, from `System`) with `layout`.
        unsafe { System.dealloc(ptr, layout) }
    }

    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        count(new_size);
        // SAFETY: forwarded unchanged.
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

/// Allocations (and reallocations) so far by the calling thread.
pub fn allocations() -> u64 {
    get(&ALLOCATIONS)
}

/// Bytes requested by them.
pub fn allocated_bytes() -> u64 {
    get(&BYTES)
}

/// Runs `publish` (one sample's iceoryx2 publish) and attributes its allocations to it.
#[inline]
pub fn attribute_publish<R>(publish: impl FnOnce() -> R) -> R {
    let before = allocations();
    let r = publish();
    add(&IN_PUBLISH, allocations() - before);
    add(&PUBLISHED, 1);
    r
}

/// Whether [`CountingAlloc`] is this process's allocator: without it every count is 0, which
/// must not read as "no allocation".
pub fn counting() -> bool {
    let before = allocations();
    let probe = std::hint::black_box(Box::new(0u64));
    drop(probe);
    allocations() > before
}

/// The daemons' command-line options for the accounting (`#[command(flatten)]`).
#[derive(Debug, Clone, Default, clap::Args)]
pub struct AllocArgs {
    /// Write the heap allocations counted in the steady-state loop (after
    /// `ipc_types::alloc::WARMUP_CYCLES` cycles) to this JSON file on exit.
    #[arg(long)]
    pub alloc_report: Option<std::path::PathBuf>,
    /// Count this many steady cycles, then stop counting (default: until exit).
    #[arg(long)]
    pub alloc_cycles: Option<u64>,
}

impl AllocArgs {
    /// The window these options ask for.
    pub fn window(&self) -> AllocWindow {
        AllocWindow::new(WARMUP_CYCLES, self.alloc_cycles)
    }
}

/// Cycles a daemon runs before its loop counts as steady.
pub const WARMUP_CYCLES: u64 = 1_000;

/// Allocation accounting over a loop's cycles after a warm-up.
#[derive(Debug, Clone, Copy)]
pub struct AllocWindow {
    warmup: u64,
    /// Steady cycles to count; later ones are not (teardown, peers leaving).
    limit: u64,
    cycles: u64,
    start_allocs: u64,
    start_bytes: u64,
    start_in_publish: u64,
    start_published: u64,
    last_allocs: u64,
    last_in_publish: u64,
    first_alloc_cycle: Option<u64>,
    counting: bool,
    /// The preloaded C-heap counter's per-thread count, if it is there.
    c_heap: Option<CHeapCounter>,
    start_c_heap: u64,
    last_c_heap: u64,
}

/// `malloc_count_thread_allocs` of `tools/malloc_count`, found in the process at run time.
type CHeapCounter = unsafe extern "C" fn() -> u64;

/// The preloaded C-heap counter, or `None` when the process runs without it.
fn c_heap_counter() -> Option<CHeapCounter> {
    // SAFETY: dlsym with a NUL-terminated name; RTLD_DEFAULT searches the loaded objects.
    let sym = unsafe { libc::dlsym(libc::RTLD_DEFAULT, c"malloc_count_thread_allocs".as_ptr()) };
    // SAFETY: the symbol is tools/malloc_count's `uint64_t malloc_count_thread_allocs(void)`.
    (!sym.is_null()).then(|| unsafe { std::mem::transmute::<*mut libc::c_void, CHeapCounter>(sym) })
}

/// What an [`AllocWindow`] saw, for the log and `--alloc-report` (the file is this type in
/// JSON; the zero-allocation test reads it back with it).
#[derive(Debug, Clone, Copy, Serialize, Deserialize, PartialEq, Eq)]
pub struct AllocReport {
    /// False when the counting allocator is not installed: the numbers mean nothing.
    pub counting: bool,
    pub warmup_cycles: u64,
    /// Cycles counted after the warm-up.
    pub steady_cycles: u64,
    /// All allocations after the warm-up.
    pub allocations: u64,
    pub bytes: u64,
    /// Of them, inside iceoryx2's publish (see the module docs).
    pub in_publish: u64,
    /// Samples published after the warm-up.
    pub published: u64,
    /// Allocations outside iceoryx2's publish: the loop's own. Must be 0.
    pub other: u64,
    /// The first steady cycle (counted from 1) with an allocation outside a publish.
    pub first_alloc_cycle: Option<u64>,
    /// Every `malloc` of the loop's thread over the same cycles, C/C++ libraries' and Rust's
    /// together, when the daemon runs with the LD_PRELOAD counter `tools/malloc_count`; `None`
    /// without it. Equal to `allocations` when no C/C++ code allocated.
    #[serde(default)]
    pub c_heap_allocations: Option<u64>,
}

impl AllocWindow {
    /// Counts from cycle `warmup` on, for `limit` cycles (`None`: until the report).
    pub fn new(warmup: u64, limit: Option<u64>) -> Self {
        Self {
            warmup,
            limit: limit.unwrap_or(u64::MAX),
            cycles: 0,
            start_allocs: 0,
            start_bytes: 0,
            start_in_publish: 0,
            start_published: 0,
            last_allocs: 0,
            last_in_publish: 0,
            first_alloc_cycle: None,
            counting: counting(),
            c_heap: c_heap_counter(),
            start_c_heap: 0,
            last_c_heap: 0,
        }
    }

    /// The preloaded counter's count for this thread (0 without it).
    #[inline]
    fn c_heap_now(&self) -> u64 {
        // SAFETY: the counter only reads a thread-local; it takes no arguments.
        self.c_heap.map_or(0, |f| unsafe { f() })
    }

    /// Whether the `limit` steady cycles have been counted.
    pub fn complete(&self) -> bool {
        self.cycles.saturating_sub(self.warmup) >= self.limit
    }

    /// Call once at the end of every loop cycle. Returns true once: in the cycle that completes
    /// the window (the daemon publishes the report then, while it keeps running).
    #[inline]
    pub fn cycle(&mut self) -> bool {
        if self.complete() {
            return false;
        }
        self.cycles += 1;
        let c_heap = self.c_heap_now();
        let now = allocations();
        let in_publish = get(&IN_PUBLISH);
        if self.cycles == self.warmup {
            self.start_allocs = now;
            self.start_bytes = allocated_bytes();
            self.start_in_publish = in_publish;
            self.start_published = get(&PUBLISHED);
            self.start_c_heap = c_heap;
        } else if self.cycles > self.warmup
            && now - self.last_allocs != in_publish - self.last_in_publish
            && self.first_alloc_cycle.is_none()
        {
            self.first_alloc_cycle = Some(self.cycles - self.warmup);
        }
        self.last_allocs = now;
        self.last_in_publish = in_publish;
        self.last_c_heap = c_heap;
        self.complete()
    }

    /// [`AllocWindow::cycle`], and in the cycle that completes the window, publishes the
    /// report (log line, and the file at `path`) while the daemon goes on.
    pub fn cycle_and_report(&mut self, daemon: &str, path: Option<&Path>) -> std::io::Result<()> {
        if self.cycle() {
            self.report().publish(daemon, path)?;
        }
        Ok(())
    }

    /// At exit: the report not published yet (an unbounded window), read before anything
    /// else allocates; `None` if [`AllocWindow::cycle_and_report`] published it already.
    pub fn finish(&self) -> Option<AllocReport> {
        (!self.complete()).then(|| self.report())
    }

    /// Read before anything else allocates at exit (the report itself, log lines).
    pub fn report(&self) -> AllocReport {
        let steady = self.cycles > self.warmup;
        let since = |now: u64, start: u64| if steady { now.saturating_sub(start) } else { 0 };
        let allocations = since(self.last_allocs, self.start_allocs);
        let in_publish = since(self.last_in_publish, self.start_in_publish);
        AllocReport {
            counting: self.counting,
            warmup_cycles: self.warmup,
            steady_cycles: self.cycles.saturating_sub(self.warmup),
            allocations,
            bytes: since(allocated_bytes(), self.start_bytes),
            in_publish,
            published: since(get(&PUBLISHED), self.start_published),
            other: allocations.saturating_sub(in_publish),
            first_alloc_cycle: self.first_alloc_cycle,
            c_heap_allocations: self
                .c_heap
                .map(|_| since(self.last_c_heap, self.start_c_heap)),
        }
    }
}

impl AllocReport {
    /// Logs the report and writes it to `path` as JSON, if given.
    pub fn publish(&self, daemon: &str, path: Option<&Path>) -> std::io::Result<()> {
        if !self.counting {
            tracing::warn!(daemon, "allocations not counted (no counting allocator)");
        } else if self.steady_cycles == 0 {
            tracing::info!(
                daemon,
                cycles = self.warmup_cycles,
                "too few cycles to count steady-state allocations"
            );
        } else {
            tracing::info!(
                daemon,
                steady_cycles = self.steady_cycles,
                allocations = self.allocations,
                in_iceoryx2_publish = self.in_publish,
                published = self.published,
                other = self.other,
                first_alloc_cycle = self.first_alloc_cycle,
                c_heap_allocations = self.c_heap_allocations,
                "heap allocations in the steady-state loop"
            );
        }
        if let Some(path) = path {
            let json = serde_json::to_string_pretty(self).map_err(std::io::Error::other)?;
            std::fs::write(path, json + "\n")?;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn without_the_counting_allocator_nothing_reads_as_zero_allocations() {
        // The test harness uses the system allocator.
        let w = AllocWindow::new(0, None);
        assert!(!w.report().counting);
    }

    #[test]
    fn the_window_starts_after_the_warmup() {
        let mut w = AllocWindow::new(3, None);
        for _ in 0..10 {
            w.cycle();
        }
        let r = w.report();
        assert_eq!(r.warmup_cycles, 3);
        assert_eq!(r.steady_cycles, 7);
        let mut w = AllocWindow::new(3, Some(4));
        for _ in 0..10 {
            w.cycle();
        }
        assert_eq!(w.report().steady_cycles, 4);
    }

    #[test]
    fn the_report_file_reads_back_as_written() {
        let mut w = AllocWindow::new(1, None);
        for _ in 0..3 {
            w.cycle();
        }
        let dir = std::env::temp_dir().join(format!("vs-alloc-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("report.json");
        let r = AllocReport {
            first_alloc_cycle: Some(2),
            other: 1,
            ..w.report()
        };
        r.publish("test", Some(&path)).unwrap();
        let text = std::fs::read_to_string(&path).unwrap();
        assert_eq!(serde_json::from_str::<AllocReport>(&text).unwrap(), r);
        let v: serde_json::Value = serde_json::from_str(&text).unwrap();
        assert_eq!(
            (v["steady_cycles"].clone(), v["other"].clone()),
            (2.into(), 1.into())
        );
        assert_eq!(v["first_alloc_cycle"], 2);
        let _ = std::fs::remove_dir_all(&dir);
    }
}
