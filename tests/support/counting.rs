//! A counting global allocator for measuring peak heap (shared by `tests/heap.rs` and the
//! benches through `#[path]`): the binary that includes it installs it with
//! `#[global_allocator] static GLOBAL: Counting = Counting;`.

use std::alloc::{GlobalAlloc, Layout, System};
use std::sync::atomic::{AtomicUsize, Ordering};

/// The system allocator, counting the bytes alive and their high-water mark.
pub struct Counting;

static LIVE: AtomicUsize = AtomicUsize::new(0);
static PEAK: AtomicUsize = AtomicUsize::new(0);

unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        let p = unsafe { System.alloc(layout) };
        if !p.is_null() {
            let now = LIVE.fetch_add(layout.size(), Ordering::Relaxed) + layout.size();
            PEAK.fetch_max(now, Ordering::Relaxed);
        }
        p
    }

    unsafe fn dealloc(&self, p: *mut u8, layout: Layout) {
        unsafe { System.dealloc(p, layout) };
        LIVE.fetch_sub(layout.size(), Ordering::Relaxed);
    }

    unsafe fn realloc(&self, p: *mut u8, layout: Layout, new: usize) -> *mut u8 {
        let q = unsafe { System.realloc(p, layout, new) };
        if !q.is_null() {
            if new >= layout.size() {
                let now =
                    LIVE.fetch_add(new - layout.size(), Ordering::Relaxed) + new - layout.size();
                PEAK.fetch_max(now, Ordering::Relaxed);
            } else {
                LIVE.fetch_sub(layout.size() - new, Ordering::Relaxed);
            }
        }
        q
    }
}

/// Peak bytes allocated by `f` beyond what was alive when it started, and its result.
///
/// faer's matrix products (private-gemm) reserve, once per thread, a packing buffer sized
/// from the L3 cache (twice the L3 size: ~1 GiB on a VM that reports 480 MiB of L3). It is
/// virtual memory, touched only as far as the packed panels reach, and it is not ours to
/// budget; so every thread that may run a product makes one first, outside the measurement.
pub fn peak_of<T>(f: impl FnOnce() -> T) -> (usize, T) {
    rayon::broadcast(|_| touch_gemm());
    touch_gemm();
    let base = LIVE.load(Ordering::Relaxed);
    PEAK.store(base, Ordering::Relaxed);
    let out = f();
    (PEAK.load(Ordering::Relaxed) - base, out)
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
