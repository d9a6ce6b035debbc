//! The bottom layer: CPU primitives that the convolution core, the tensor operations and the
//! models' inference forms share. Code compiled for the CPU's widest vectors
//! (`multiversion`), the vectorised exponential and the elementwise kernels built on it, and
//! access to the host buffers of burn-flex tensors.

use burn::tensor::{DType, Device, Tensor};

/// `exp(x)` for f32 in straight-line arithmetic the compiler vectorises: `2^n * p(r)` with
/// `x = n ln 2 + r`, `|r| <= ln 2 / 2`, and a degree-6 polynomial (relative error about 2e-7,
/// flushed to 0 / saturated outside [-87, 88]).
#[inline(always)]
pub(crate) fn exp_poly(x: f32) -> f32 {
    let x = x.clamp(-87.0, 88.0);
    // Round to nearest by adding and subtracting 1.5 * 2^23: plain float arithmetic, where
    // `f32::round` is a libm call on baseline x86-64 and stops the loop from vectorising. The
    // sum's low mantissa bits are then `n` itself, so `2^n` is built with integer arithmetic
    // on the bits, not with a (saturating, scalar) float-to-int cast.
    const SHIFT: f32 = 12_582_912.0;
    let t = x * std::f32::consts::LOG2_E + SHIFT;
    let n = t - SHIFT;
    // ln 2 split in two for an exact reduction.
    let r = x - n * 0.693_145_75 - n * 1.428_606_8e-6;
    let p = 1.0
        + r * (1.0
            + r * (0.5
                + r * (0.166_666_67 + r * (0.041_666_41 + r * (0.008_333_5 + r * 0.001_392_9)))));
    let n_bits = t.to_bits().wrapping_sub(SHIFT.to_bits());
    p * f32::from_bits(n_bits.wrapping_add(127) << 23)
}

/// LeakyReLU over a slice, in place (see
/// [`leaky_relu_inference`](crate::ops::leaky_relu_inference)).
pub fn leaky_relu_in_place(values: &mut [f32], slope: f32) {
    values
        .iter_mut()
        .for_each(|v| *v = if *v >= 0.0 { *v } else { *v * slope });
}

/// `tanh` over a slice, in place (see [`tanh_inference`](crate::ops::tanh_inference)).
pub fn tanh_in_place(values: &mut [f32]) {
    #[inline(always)]
    fn tanh(values: &mut [f32]) {
        for x in values {
            *x = 1.0 - 2.0 / (1.0 + exp_poly(2.0 * *x));
        }
    }
    multiversion(
        #[inline(always)]
        || tanh(values),
    )
}

/// Values an elementwise task takes at a time (64 KiB): enough that handing tasks to threads
/// costs little beside the work.
pub(crate) const CHUNK: usize = 16 * 1024;

/// A raw pointer to an output buffer that parallel tasks share, each writing its own part
/// (tiles, rows) and none another's.
#[derive(Clone, Copy)]
pub(crate) struct OutPtr(pub(crate) *mut f32);
// SAFETY: every task writes its own part of the output, never another's.
unsafe impl Send for OutPtr {}
unsafe impl Sync for OutPtr {}

impl OutPtr {
    /// Through a method, so closures capture the whole (Sync) wrapper, not its raw field.
    pub(crate) fn get(self) -> *mut f32 {
        self.0
    }
}

/// `len` zeros, written over threads in chunks: a large buffer's zeroing is otherwise one
/// thread's `memset` while the others wait.
pub(crate) fn zeros(len: usize) -> Vec<f32> {
    use rayon::prelude::*;
    let mut v = Vec::with_capacity(len);
    v.spare_capacity_mut()
        .par_chunks_mut(CHUNK)
        .for_each(|c| c.fill(std::mem::MaybeUninit::new(0.0)));
    // SAFETY: the chunks cover the `len` elements, each written just above.
    unsafe { v.set_len(len) };
    v
}

/// The size from which glibc's allocator always maps a buffer afresh (its `mmap` threshold
/// grows to this at most): such a buffer comes zeroed from the kernel, page by page as it is
/// first written.
const FRESHLY_MAPPED: usize = 32 << 20;

/// `len` zeros for a block's output that its layers then write: a large buffer by `calloc`,
/// whose pages come zeroed from the kernel (zeroing them again would be a whole extra pass),
/// a smaller one, which the allocator may hand back from freed memory and `calloc` would clear
/// with one thread's `memset`, zeroed over threads ([`zeros`]).
pub(crate) fn zeroed(len: usize) -> Vec<f32> {
    if len * size_of::<f32>() >= FRESHLY_MAPPED {
        vec![0.0; len]
    } else {
        zeros(len)
    }
}

/// `dst.copy_from_slice(src)` in chunks over threads: a map copied into a block's output is
/// otherwise one thread's `memcpy` while the others wait.
pub(crate) fn copy_over_threads(dst: &mut [f32], src: &[f32]) {
    use rayon::prelude::*;
    assert_eq!(dst.len(), src.len(), "a copy between buffers of one length");
    dst.par_chunks_mut(CHUNK)
        .zip(src.par_chunks(CHUNK))
        .for_each(|(d, s)| d.copy_from_slice(s));
}

/// `a += b` elementwise, split over threads: a residual added on the host.
pub fn add_in_place(a: &mut [f32], b: &[f32]) {
    zip_in_place(a, b, |a, b| a + b)
}

/// `a[i] = f(a[i], b[i])`, split over threads in chunks, each compiled for the CPU's widest
/// vectors (`multiversion`).
pub(crate) fn zip_in_place(a: &mut [f32], b: &[f32], f: impl Fn(f32, f32) -> f32 + Copy + Sync) {
    use rayon::prelude::*;
    a.par_chunks_mut(CHUNK)
        .zip(b.par_chunks(CHUNK))
        .for_each(|(a, b)| {
            multiversion(
                #[inline(always)]
                || a.iter_mut().zip(b).for_each(|(a, &b)| *a = f(*a, b)),
            )
        });
}

/// SiLU over a slice, in place, with the vectorised exponential (see [`silu_inference`](crate::ops::silu_inference)).
pub fn silu_in_place(values: &mut [f32]) {
    #[inline(always)]
    fn silu(values: &mut [f32]) {
        for x in values {
            *x /= 1.0 + exp_poly(-*x);
        }
    }
    multiversion(
        #[inline(always)]
        || silu(values),
    )
}

/// The logistic sigmoid over a slice, in place (see [`sigmoid_inference`](crate::ops::sigmoid_inference)).
pub fn sigmoid_in_place(values: &mut [f32]) {
    #[inline(always)]
    fn sigmoid(values: &mut [f32]) {
        for x in values {
            *x = 1.0 / (1.0 + exp_poly(-*x));
        }
    }
    multiversion(
        #[inline(always)]
        || sigmoid(values),
    )
}

/// Runs `body` compiled for AVX-512 or AVX2 where the CPU has them: the crate itself targets
/// baseline x86-64, whose SSE2 code runs a loop at a quarter of the width. `body` is a closure,
/// not a pointer, so each copy compiles it for its own instruction set, provided it is inlined:
/// give it `#[inline(always)]` (LLVM leaves a large closure a call, compiled for the baseline;
/// measured in Adam's update and Winograd's weight transform).
#[inline(always)]
pub(crate) fn multiversion<R>(body: impl FnOnce() -> R) -> R {
    #[cfg(target_arch = "x86_64")]
    {
        #[target_feature(enable = "avx512f,avx2,fma")]
        fn avx512<R>(body: impl FnOnce() -> R) -> R {
            body()
        }
        #[target_feature(enable = "avx2,fma")]
        fn avx2<R>(body: impl FnOnce() -> R) -> R {
            body()
        }
        if std::arch::is_x86_feature_detected!("avx512f") {
            // SAFETY: the CPU has the feature, just checked.
            return unsafe { avx512(body) };
        }
        if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma")
        {
            // SAFETY: as above.
            return unsafe { avx2(body) };
        }
    }
    body()
}

/// Whether a tensor can take the CPU core: f32 on burn-flex, outside autodiff (burn's device
/// equality ignores autodiff, and the core's host buffers would cut the graph: a tensor that
/// needs gradients takes burn's operations).
pub fn on_core<const D: usize>(x: &Tensor<D>) -> bool {
    let device = x.device();
    device == Device::flex() && !device.is_autodiff() && x.dtype() == DType::F32
}

/// Whether a tensor takes the core's training operations ([`conv2d_trained`](crate::conv::conv2d_trained),
/// [`batch_norm_act`](crate::nn::batch_norm_act), [`leaky_relu_act`](crate::nn::leaky_relu_act)):
/// f32 on burn-flex inside autodiff, outside [`with_burn_operations`].
pub fn trains_on_core<const D: usize>(x: &Tensor<D>) -> bool {
    let device = x.device();
    device == Device::flex()
        && device.is_autodiff()
        && x.dtype() == DType::F32
        && !TRAINING.get().burn_only
}

/// How this thread runs the core's operations: the choices of [`with_burn_operations`] (in
/// training) and [`with_products_in`](crate::conv::with_products_in).
#[derive(Clone, Copy)]
struct Training {
    burn_only: bool,
    bf16_products: bool,
}

thread_local! {
    /// This thread's [`Training`] choices, set for the closures that make them.
    static TRAINING: std::cell::Cell<Training> = const {
        std::cell::Cell::new(Training { burn_only: false, bf16_products: false })
    };
}

/// Restores the thread's choices when dropped, a panic included.
struct Restore(Training);

impl Drop for Restore {
    fn drop(&mut self) {
        TRAINING.set(self.0);
    }
}

/// Runs `f` with this thread's choices changed by `change`, then restores them.
fn with_training<R>(change: impl FnOnce(&mut Training), f: impl FnOnce() -> R) -> R {
    let mut now = TRAINING.get();
    let _restore = Restore(now);
    change(&mut now);
    TRAINING.set(now);
    f()
}

/// Runs `f` with burn's own operations in training on this thread, the core's convolutions,
/// BatchNorms and LeakyReLUs left out: the reference the core's operations are checked against, and the
/// way to time the two alike.
pub fn with_burn_operations<R>(f: impl FnOnce() -> R) -> R {
    with_training(|t| t.burn_only = true, f)
}

/// Runs `f` with the core's convolutions on this thread multiplying in bf16 or not (the flag
/// under [`with_products_in`](crate::conv::with_products_in)).
pub(crate) fn with_bf16_products<R>(on: bool, f: impl FnOnce() -> R) -> R {
    with_training(|t| t.bf16_products = on, f)
}

/// Whether this thread's convolutions on the core multiply in bf16 ([`with_bf16_products`]).
pub(crate) fn bf16_products() -> bool {
    TRAINING.get().bf16_products
}

/// Runs `f` on the first thread of rayon's pool (at once where the caller is that thread),
/// with the caller's [`with_burn_operations`] and
/// [`with_products_in`](crate::conv::with_products_in) choices: a step's or a forward pass's
/// serial work between its parallel passes then shares the cores with the pool's other threads
/// only, and each pass hands its tasks to them from inside the pool, where from a thread outside
/// it every pass would wake the pool and sleep until the pool is done (measured: a training step
/// 0.90-0.94x its time so, a forward pass of YOLOv5 or the generator about 0.95x, BENCHMARKS.md;
/// the models' `forward` run on it where the process has one malloc arena,
/// [`malloc_for_the_pool`]). Always the same thread, because a BatchNorm's running statistics
/// (burn's `RunningState`) keep one pending update per thread and average them when read: steps
/// on whichever thread was free made a run's statistics, and so its resumption, depend on the
/// threads' timing. After `f`, where [`malloc_for_the_pool`] was set, the heap it grew goes on
/// huge pages ([`heap_on_huge_pages`]).
pub fn on_pool<R: Send>(f: impl FnOnce() -> R + Send) -> R {
    #[cfg(test)]
    ON_POOL_CALLS.set(ON_POOL_CALLS.get() + 1);
    if rayon::current_thread_index() == Some(0) {
        return f();
    }
    let choices = TRAINING.get();
    let task = std::sync::Mutex::new(Some(f));
    let out = std::sync::Mutex::new(None);
    // Every thread of the pool runs this once; the first runs `f`, the others go back to work
    // (its parallel passes among it).
    rayon::broadcast(|ctx| {
        if ctx.index() != 0 {
            return;
        }
        let f = task.lock().ok().and_then(|mut t| t.take());
        if let Some(f) = f {
            let r = with_training(|t| *t = choices, f);
            if let Ok(mut out) = out.lock() {
                *out = Some(r);
            }
        }
    });
    if HUGE_HEAP.load(std::sync::atomic::Ordering::Relaxed) {
        heap_on_huge_pages();
    }
    out.into_inner()
        .ok()
        .flatten()
        .expect("the pool's first thread ran the task (a panic in it propagates first)")
}

#[cfg(test)]
thread_local! {
    /// Calls of [`on_pool`] made on this thread: tests' proof that a pass goes through it.
    pub(crate) static ON_POOL_CALLS: std::cell::Cell<usize> = const { std::cell::Cell::new(0) };
    /// This thread's choice for [`forward_on_pool`], over the process's arena (tests).
    pub(crate) static FORWARD_ON_POOL: std::cell::Cell<Option<bool>> = const { std::cell::Cell::new(None) };
}

/// Sets glibc's malloc up for programs that run the models on the pool ([`on_pool`]): training
/// steps always, forward passes once this is set (`forward_on_pool`). One arena: the buffers
/// are allocated on the pool's threads, and glibc gives each thread an arena of its own, which
/// freed tensors of one step leave fragmented for the next (a 256x192 step's peak memory
/// 925-1172 MiB against 768 with one arena, at the same speed; a forward pass's 11-31 MiB more).
/// Buffers up to glibc's largest threshold (32 MiB) from the heap and no trimming of it:
/// otherwise each step maps and unmaps its large tensors afresh, and the kernel's page faults
/// and TLB shootdowns cost more than Adam's arithmetic (BENCHMARKS.md). And the heap on huge
/// pages where the kernel has them ([`heap_on_huge_pages`], after each pass on the pool). A
/// process-wide setting, so a library does not make it for its users: `bench`, `train_dehazer`
/// and the examples that run the models frame after frame (`servo_sim`, `servo_sweep`,
/// `evaluate`, `detect_range`) call it first thing. Returns whether all was set (false off
/// glibc).
pub fn malloc_for_the_pool() -> bool {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    {
        const MMAP_THRESHOLD_MAX: libc::c_int = 32 << 20;
        // SAFETY: mallopt only sets options of the allocator, each one of glibc's, in range.
        let one_arena = unsafe { libc::mallopt(libc::M_ARENA_MAX, 1) == 1 };
        ONE_ARENA.store(one_arena, std::sync::atomic::Ordering::Relaxed);
        // SAFETY: as above.
        let set = unsafe {
            one_arena
                && libc::mallopt(libc::M_MMAP_THRESHOLD, MMAP_THRESHOLD_MAX) == 1
                && libc::mallopt(libc::M_TRIM_THRESHOLD, libc::c_int::MAX) == 1
        };
        HUGE_HEAP.store(set, std::sync::atomic::Ordering::Relaxed);
        set
    }
    #[cfg(not(all(target_os = "linux", target_env = "gnu")))]
    {
        false
    }
}

/// Whether [`malloc_for_the_pool`] gave the process one malloc arena.
static ONE_ARENA: std::sync::atomic::AtomicBool = std::sync::atomic::AtomicBool::new(false);

/// Whether [`malloc_for_the_pool`] set the process's buffers in the heap, so that passes on the
/// pool put it on huge pages ([`heap_on_huge_pages`]).
static HUGE_HEAP: std::sync::atomic::AtomicBool = std::sync::atomic::AtomicBool::new(false);

/// The size of a transparent huge page (x86-64's and most 64-bit Linux's).
const HUGE_PAGE: usize = 2 << 20;

/// Asks the kernel to back the heap grown since the last call with huge pages, the parts of it
/// already touched too (`MADV_HUGEPAGE`, then `MADV_COLLAPSE`, Linux 6.1 and later; a no-op
/// where the kernel refuses): a model's weights and maps span 100-300 MiB, which on 4 KiB
/// pages are tens of thousands of TLB entries, and under a hypervisor each miss walks two page
/// tables (measured in BENCHMARKS.md, stop 48). The heap stops growing after a pass or two, and
/// then a call costs a comparison. The heap is glibc's main arena: the arenas of threads that
/// allocated before [`malloc_for_the_pool`] are not covered. Returns the bytes newly advised.
pub fn heap_on_huge_pages() -> usize {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    {
        use std::sync::atomic::Ordering;
        /// Where the heap starts, read once it exists: it never moves.
        static HEAP_START: std::sync::OnceLock<usize> = std::sync::OnceLock::new();
        /// Where the heap is on huge pages up to.
        static ADVISED_TO: std::sync::atomic::AtomicUsize = std::sync::atomic::AtomicUsize::new(0);
        let start = match HEAP_START.get() {
            Some(&start) => start,
            None => match heap_start() {
                Some(start) => *HEAP_START.get_or_init(|| start),
                None => return 0,
            },
        };
        // SAFETY: `sbrk(0)` returns the current end of the heap and changes nothing.
        let end = unsafe { libc::sbrk(0) } as usize;
        let from = ADVISED_TO.load(Ordering::Relaxed);
        let (a, b) = (
            from.max(start.next_multiple_of(HUGE_PAGE)),
            end / HUGE_PAGE * HUGE_PAGE,
        );
        // A range one caller claims, so that two never advise the same pages.
        if b <= a
            || ADVISED_TO
                .compare_exchange(from, b, Ordering::Relaxed, Ordering::Relaxed)
                .is_err()
        {
            return 0;
        }
        let at = a as *mut libc::c_void;
        // SAFETY: `a .. b` lies inside the heap, mapped memory of this process; both advices
        // change how its pages are backed, never their contents.
        unsafe {
            libc::madvise(at, b - a, libc::MADV_HUGEPAGE);
            libc::madvise(at, b - a, libc::MADV_COLLAPSE);
        }
        b - a
    }
    #[cfg(not(all(target_os = "linux", target_env = "gnu")))]
    {
        0
    }
}

/// Where the heap (`[heap]` in `/proc/self/maps`) starts, if the process has one.
#[cfg(all(target_os = "linux", target_env = "gnu"))]
fn heap_start() -> Option<usize> {
    let maps = std::fs::read_to_string("/proc/self/maps").ok()?;
    let line = maps.lines().find(|l| l.ends_with("[heap]"))?;
    let (start, _) = line.split_once('-')?;
    usize::from_str_radix(start, 16).ok()
}

/// Runs a model's forward pass `f` on the pool's first thread ([`on_pool`]) where the process
/// has one malloc arena ([`malloc_for_the_pool`]), on the calling thread otherwise. On the pool
/// each parallel pass hands its tasks to the other threads from inside it, where from outside
/// it wakes the pool and sleeps until the pool is done (measured: a forward pass of YOLOv5 or
/// the generator about 0.95x its time, BENCHMARKS.md); but with glibc's arena per thread the
/// pass's buffers would come from the pool thread's own arena, beside the caller's, for 11-31
/// MiB more at the peak, which a library does not impose.
pub(crate) fn forward_on_pool<R: Send>(f: impl FnOnce() -> R + Send) -> R {
    let pool = ONE_ARENA.load(std::sync::atomic::Ordering::Relaxed);
    #[cfg(test)]
    let pool = FORWARD_ON_POOL.get().unwrap_or(pool);
    if pool { on_pool(f) } else { f() }
}

/// Host views of burn-flex tensors and their recording in burn's autodiff graph, for the core's
/// autodiff operations.
pub(crate) mod host {
    use burn::backend::Flex;
    use burn::backend::autodiff::Autodiff;
    use burn::backend::autodiff::checkpoint::strategy::CheckpointStrategy;
    use burn::backend::autodiff::ops::{Backward, OpsKind};
    use burn::backend::tensor::FloatTensor;
    use burn::tensor::TensorData;
    use burn_flex::FlexTensor;

    /// The forward output `y` of an operation on `parents`, recorded with its backward `step` and
    /// the state `saved` makes where a parent needs a gradient; and whether it was recorded.
    pub(crate) fn record<S, C, const N: usize>(
        step: S,
        parents: [&FloatTensor<Autodiff<Flex, C>>; N],
        saved: impl FnOnce() -> S::State,
        y: FlexTensor,
    ) -> (FloatTensor<Autodiff<Flex, C>>, bool)
    where
        S: Backward<Flex, N>,
        C: CheckpointStrategy,
    {
        match step
            .prepare::<C>(parents.map(|t| t.node()))
            .compute_bound()
            .stateful()
        {
            OpsKind::Tracked(prep) => (prep.finish(saved(), y), true),
            OpsKind::UnTracked(prep) => (prep.finish(y), false),
        }
    }

    /// A contiguous f32 copy of `t` where it is a view (a tensor's own buffer otherwise).
    pub(crate) fn contiguous(t: &FlexTensor) -> FlexTensor {
        if t.as_slice::<f32>().is_some() {
            t.clone()
        } else {
            t.to_contiguous()
        }
    }

    /// The values of a tensor made contiguous by [`contiguous`].
    pub(crate) fn values(t: &FlexTensor) -> &[f32] {
        t.as_slice::<f32>()
            .expect("a contiguous f32 tensor (made so by `contiguous`)")
    }

    /// The tensor's dims.
    pub(crate) fn shape(t: &FlexTensor) -> Vec<usize> {
        t.layout().shape().to_vec()
    }

    /// A tensor of `values` in `shape`.
    pub(crate) fn flex(values: Vec<f32>, shape: impl Into<Vec<usize>>) -> FlexTensor {
        FlexTensor::from_data(TensorData::new(values, shape.into()))
    }
}

/// Calls `f` with the values of a contiguous f32 tensor of burn-flex, borrowed: a tensor
/// whose buffer is shared (a residual branch keeps it) would otherwise be copied whole.
pub(crate) fn with_host_values<const D: usize, R>(
    x: &Tensor<D>,
    f: impl FnOnce(&[f32]) -> R,
) -> Option<R> {
    let t = x.clone().try_into_primitive::<burn_flex::Flex>().ok()?;
    t.as_slice::<f32>().map(f)
}

/// The values of a tensor as f32 on the host.
pub(crate) fn host_values<const D: usize>(t: Tensor<D>) -> Option<Vec<f32>> {
    t.into_data().try_into_vec::<f32>().ok()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn on_pool_runs_on_the_pool_with_the_callers_choice_of_operations() {
        let burn_only = || TRAINING.get().burn_only;
        let (index, burn) = on_pool(|| (rayon::current_thread_index(), burn_only()));
        assert_eq!(index, Some(0), "ran on the pool's first thread");
        let from_a_worker = rayon::broadcast(|_| on_pool(rayon::current_thread_index));
        assert!(
            from_a_worker.iter().all(|&i| i == Some(0)),
            "from every thread of the pool too: {from_a_worker:?}"
        );
        assert!(!burn);
        assert!(
            with_burn_operations(|| on_pool(burn_only)),
            "with_burn_operations reaches the pool's thread"
        );
        assert!(!burn_only(), "and is restored on the caller's");
        let both = with_bf16_products(true, || {
            with_burn_operations(|| on_pool(|| (bf16_products(), burn_only())))
        });
        assert_eq!(both, (true, true), "both choices reach it");
        assert!(!bf16_products(), "and are restored");
    }

    #[test]
    fn a_copy_over_threads_is_the_copy_at_every_length() {
        for len in [0, 1, CHUNK - 1, CHUNK, 3 * CHUNK + 5] {
            let src: Vec<f32> = (0..len).map(|i| i as f32 * 0.5 - 7.0).collect();
            let mut dst = vec![f32::NAN; len];
            copy_over_threads(&mut dst, &src);
            assert_eq!(dst, src, "{len} values");
        }
    }

    #[test]
    fn zeros_are_zeros_at_every_length() {
        let mapped = FRESHLY_MAPPED / size_of::<f32>();
        for len in [0, 1, CHUNK - 1, CHUNK, 3 * CHUNK + 5, mapped - 1, mapped] {
            for z in [zeros(len), zeroed(len)] {
                assert_eq!(z.len(), len);
                assert!(z.iter().all(|&v| v == 0.0));
            }
        }
    }
}
