//! A counting global allocator for measuring peak heap (shared by `tests/heap.rs` and the
//! benches through `#[path]`): the binary that includes it installs it with
//! `#[global_allocator] static GLOBAL: Counting = Counting;`.

use std::alloc::{GlobalAlloc, Layout, System};
use std::sync::atomic::{AtomicUsize, Ordering};

/// The system allocator, counting the bytes alive and their high-water mark.
///
/// Once [`learn_packing_buffer`] has run, blocks of exactly the size of faer's per-thread
/// packing buffer (see [`peak_of`]) are not counted as heap but only as a number, in
/// [`packing_buffers`]: they are address space of which only the packed panels are touched.
pub struct Counting;

static LIVE: AtomicUsize = AtomicUsize::new(0);
static PEAK: AtomicUsize = AtomicUsize::new(0);
/// The largest block made since it was last reset (to learn the packing buffer's size).
static LARGEST: AtomicUsize = AtomicUsize::new(0);
/// The size of faer's packing buffer, once learned (0 before).
static PACKING: AtomicUsize = AtomicUsize::new(0);
static PACKING_COUNT: AtomicUsize = AtomicUsize::new(0);

/// Learn the size of faer's per-thread packing buffer on this machine (it follows the L3
/// size): a fresh thread makes one, and it is the largest block made meanwhile.
fn learn_packing_buffer() -> usize {
    LARGEST.store(0, Ordering::Relaxed);
    std::thread::spawn(touch_gemm).join().unwrap();
    let size = LARGEST.load(Ordering::Relaxed);
    // The thread freed its buffer when it ended, while it still counted as heap.
    PACKING.store(size, Ordering::Relaxed);
    size
}

/// How many packing buffers were made since [`learn_packing_buffer`].
#[allow(dead_code)]
pub fn packing_buffers() -> usize {
    PACKING_COUNT.load(Ordering::Relaxed)
}

/// Start a new heap high-water mark from the bytes alive now; returns them.
fn reset_peak() -> usize {
    let base = LIVE.load(Ordering::Relaxed);
    PEAK.store(base, Ordering::Relaxed);
    base
}

/// The heap high-water mark since the last [`reset_peak`].
fn peak() -> usize {
    PEAK.load(Ordering::Relaxed)
}

fn is_packing(size: usize) -> bool {
    size == PACKING.load(Ordering::Relaxed)
}

fn count_alloc(size: usize) {
    LARGEST.fetch_max(size, Ordering::Relaxed);
    if is_packing(size) {
        PACKING_COUNT.fetch_add(1, Ordering::Relaxed);
    } else {
        let now = LIVE.fetch_add(size, Ordering::Relaxed) + size;
        PEAK.fetch_max(now, Ordering::Relaxed);
    }
}

fn count_free(size: usize) {
    if !is_packing(size) {
        LIVE.fetch_sub(size, Ordering::Relaxed);
    }
}

unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        let p = unsafe { System.alloc(layout) };
        if !p.is_null() {
            count_alloc(layout.size());
        }
        p
    }

    unsafe fn dealloc(&self, p: *mut u8, layout: Layout) {
        unsafe { System.dealloc(p, layout) };
        count_free(layout.size());
    }

    unsafe fn realloc(&self, p: *mut u8, layout: Layout, new: usize) -> *mut u8 {
        let q = unsafe { System.realloc(p, layout, new) };
        if !q.is_null() {
            // Counted as a free of the old block after the new one is made: the high-water
            // mark is then an upper bound even when the block grows in place.
            count_alloc(new);
            count_free(layout.size());
        }
        q
    }
}

/// Peak bytes allocated by `f` beyond what was alive when it started, and its result.
///
/// faer's matrix products (private-gemm) reserve, once per thread, a packing buffer sized
/// from the L3 cache (twice the L3 size: ~1 GiB on a VM that reports 480 MiB of L3). It is
/// virtual memory, touched only as far as the packed panels reach, and it is not ours to
/// budget; so it is left out ([`learn_packing_buffer`]), on whichever threads `f` runs.
pub fn peak_of<T>(f: impl FnOnce() -> T) -> (usize, T) {
    learn_packing_buffer();
    let base = reset_peak();
    let out = f();
    (peak() - base, out)
}

/// A product large enough to go through private-gemm (not faer's small-matrix kernels).
fn touch_gemm() {
    let a = faer::Mat::<f64>::from_fn(256, 256, |i, j| (i + j) as f64);
    let mut c = faer::Mat::<f64>::zeros(256, 256);
    faer::linalg::matmul::matmul(
        c.as_mut(),
        faer::Accum::Replace,
        a.as_ref(),
        a.as_ref(),
        1.0,
        faer::Par::Seq,
    );
}
