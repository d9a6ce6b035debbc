//! AMX's tile multiply for the bf16 pairs path: `TDPBF16PS` multiplies a tile of 8 rows of
//! 16 weight pairs by a tile of 16 pixel-pair rows into 8 x 16 f32 sums, the work of 128
//! `VDPBF16PS` in one instruction. The pairs kernel's tile (`MR x NR` = 8 x 48, over `kc`
//! pairs) keeps its shape: three accumulator tiles side by side, one weight tile and three
//! pixel tiles a step of 16 pairs. The pixel panels are the pairs kernel's own, already in the
//! pair order the tile unit reads (a row of 48 pixel pairs per pair of the reduction); the
//! weights are laid out again once, a tile's rows each holding 16 consecutive pairs
//! ([`pack_weights`]).
//!
//! The tile instructions are issued through [`Tiles`]: [`Hardware`] by `asm!`, or an emulation
//! of the same instructions with the architecture's shape rules ([`Emulated`]), which tests run
//! on CPUs without AMX too (the layout, strides and configuration) and against which the
//! hardware's first product is checked before the pairs path uses it.

use super::Activation;
use super::kernel::Start;
use super::pairs::{MR, NR};

// The emulation serves the hardware's check (Linux on x86-64) and the tests.
#[cfg(any(test, all(target_arch = "x86_64", target_os = "linux")))]
mod emulated;
#[cfg(test)]
mod tests;

#[cfg(any(test, all(target_arch = "x86_64", target_os = "linux")))]
use emulated::Emulated;

/// Pairs of the reduction in one tile step: a tile row is 64 bytes.
pub(super) const STEP: usize = 16;
/// Bytes of a tile row.
const ROW_BYTES: u16 = 64;
/// Tiles of the kernel: three accumulators, the weights, three pixel tiles.
const C: [u8; 3] = [0, 1, 2];
const A: u8 = 3;
const B: [u8; 3] = [4, 5, 6];

/// The 64-byte operand of `LDTILECFG`: palette 1, and each tile's rows and bytes per row.
#[repr(C, align(64))]
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(super) struct TileConfig {
    palette: u8,
    start_row: u8,
    reserved: [u8; 14],
    colsb: [u16; 16],
    rows: [u8; 16],
}

impl TileConfig {
    /// The kernel's tiles: accumulators and weights `MR` rows, pixels `STEP` rows, every row
    /// 64 bytes.
    pub(super) fn kernel() -> TileConfig {
        let mut cfg = TileConfig {
            palette: 1,
            start_row: 0,
            reserved: [0; 14],
            colsb: [0; 16],
            rows: [0; 16],
        };
        for t in C.into_iter().chain([A]) {
            cfg.rows[t as usize] = MR as u8;
            cfg.colsb[t as usize] = ROW_BYTES;
        }
        for t in B {
            cfg.rows[t as usize] = STEP as u8;
            cfg.colsb[t as usize] = ROW_BYTES;
        }
        cfg
    }
}

/// The tile instructions the kernel uses.
pub(super) trait Tiles {
    /// `LDTILECFG`.
    ///
    /// # Safety
    /// The tile unit is enabled for this process ([`available`]).
    unsafe fn configure(&mut self, cfg: &TileConfig);
    /// `TILELOADD tmm[t], [p + stride * row]`, for the configured rows and bytes.
    ///
    /// # Safety
    /// `p` readable for every configured row, `stride` apart.
    unsafe fn load(&mut self, t: u8, p: *const u8, stride: usize);
    /// `TILESTORED [p + stride * row], tmm[t]`.
    ///
    /// # Safety
    /// `p` writable for every configured row, `stride` apart.
    unsafe fn store(&mut self, t: u8, p: *mut u8, stride: usize);
    /// `TDPBF16PS tmm[c], tmm[a], tmm[b]`: `C[m][n] += A[m][2k] B[k][2n] + A[m][2k+1] B[k][2n+1]`.
    ///
    /// # Safety
    /// Tiles configured with shapes that agree.
    unsafe fn dot(&mut self, c: u8, a: u8, b: u8);
    /// `TILERELEASE`.
    ///
    /// # Safety
    /// As [`Tiles::configure`].
    unsafe fn release(&mut self);
}

/// The CPU's own tile unit.
#[cfg(target_arch = "x86_64")]
pub(super) struct Hardware;

/// `tmm` registers are named in the instruction: one arm per register.
#[cfg(target_arch = "x86_64")]
macro_rules! by_tile {
    ($t:expr, $asm:literal, $($operands:tt)*) => {
        match $t {
            0 => std::arch::asm!($asm, t = const 0, $($operands)*),
            1 => std::arch::asm!($asm, t = const 1, $($operands)*),
            2 => std::arch::asm!($asm, t = const 2, $($operands)*),
            3 => std::arch::asm!($asm, t = const 3, $($operands)*),
            4 => std::arch::asm!($asm, t = const 4, $($operands)*),
            5 => std::arch::asm!($asm, t = const 5, $($operands)*),
            6 => std::arch::asm!($asm, t = const 6, $($operands)*),
            7 => std::arch::asm!($asm, t = const 7, $($operands)*),
            _ => unreachable!("eight tile registers"),
        }
    };
}

#[cfg(target_arch = "x86_64")]
impl Tiles for Hardware {
    #[inline(always)]
    unsafe fn configure(&mut self, cfg: &TileConfig) {
        // SAFETY: the caller's contract; `cfg` is the 64-byte operand.
        unsafe {
            std::arch::asm!("ldtilecfg [{}]", in(reg) cfg as *const TileConfig, options(nostack))
        }
    }

    #[inline(always)]
    unsafe fn load(&mut self, t: u8, p: *const u8, stride: usize) {
        // SAFETY: the caller's contract.
        unsafe {
            by_tile!(t, "tileloadd tmm{t}, [{p} + {s} * 1]", p = in(reg) p, s = in(reg) stride,
                options(nostack, readonly))
        }
    }

    #[inline(always)]
    unsafe fn store(&mut self, t: u8, p: *mut u8, stride: usize) {
        // SAFETY: the caller's contract.
        unsafe {
            by_tile!(t, "tilestored [{p} + {s} * 1], tmm{t}", p = in(reg) p, s = in(reg) stride,
                options(nostack))
        }
    }

    #[inline(always)]
    unsafe fn dot(&mut self, c: u8, a: u8, b: u8) {
        // SAFETY: the caller's contract. The kernel's three products, by name.
        unsafe {
            match (c, a, b) {
                (0, 3, 4) => std::arch::asm!("tdpbf16ps tmm0, tmm3, tmm4", options(nostack)),
                (1, 3, 5) => std::arch::asm!("tdpbf16ps tmm1, tmm3, tmm5", options(nostack)),
                (2, 3, 6) => std::arch::asm!("tdpbf16ps tmm2, tmm3, tmm6", options(nostack)),
                _ => unreachable!("the kernel's products are tmm0-2 += tmm3 . tmm4-6"),
            }
        }
    }

    #[inline(always)]
    unsafe fn release(&mut self) {
        // SAFETY: the caller's contract.
        unsafe { std::arch::asm!("tilerelease", options(nostack)) }
    }
}

/// Whether this CPU and OS run AMX-BF16: CPUID's AMX-TILE and AMX-BF16, the OS saving tile
/// state (XCR0 bits 17 and 18), the Linux kernel's grant of tile data to this process, and a
/// product checked against the emulated unit. Asked once per process; `USV_VISION_AMX=off`
/// says no, to compare the kernels on a CPU that has both.
pub fn available() -> bool {
    static AVAILABLE: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    *AVAILABLE.get_or_init(|| {
        if std::env::var_os("USV_VISION_AMX").is_some_and(|v| v == "off") {
            return false;
        }
        detect() && self_check()
    })
}

/// The kernel the bf16 pairs path runs here: `"amx"`, `"avx512bf16"` or `"f32"` (no bf16
/// products on this CPU), for tests and benchmarks to print.
pub fn bf16_kernel() -> &'static str {
    if !super::pairs::available() {
        "f32"
    } else if available() {
        "amx"
    } else {
        "avx512bf16"
    }
}

#[cfg(all(target_arch = "x86_64", target_os = "linux"))]
fn detect() -> bool {
    use std::arch::x86_64::{__cpuid, __cpuid_count};
    /// `ARCH_REQ_XCOMP_PERM` and the tile data's XSAVE component.
    const REQ_XCOMP_PERM: libc::c_long = 0x1023;
    const XTILEDATA: libc::c_long = 18;
    if !std::arch::is_x86_feature_detected!("avx512f") {
        return false;
    }
    let leaf7 = (__cpuid(0).eax >= 7).then(|| __cpuid_count(7, 0));
    let Some(leaf7) = leaf7 else {
        return false;
    };
    let (tile, bf16) = ((leaf7.edx >> 24) & 1 == 1, (leaf7.edx >> 22) & 1 == 1);
    let osxsave = (__cpuid(1).ecx >> 27) & 1 == 1;
    if !(tile && bf16 && osxsave) {
        return false;
    }
    let xcr0: u64;
    // SAFETY: XGETBV with ECX = 0 is allowed wherever OSXSAVE is set (checked above).
    unsafe {
        let (lo, hi): (u32, u32);
        std::arch::asm!("xgetbv", in("ecx") 0, out("eax") lo, out("edx") hi, options(nomem, nostack));
        xcr0 = u64::from(hi) << 32 | u64::from(lo);
    }
    if (xcr0 >> 17) & 3 != 3 {
        return false;
    }
    // SAFETY: a plain system call with integer arguments.
    unsafe { libc::syscall(libc::SYS_arch_prctl, REQ_XCOMP_PERM, XTILEDATA) == 0 }
}

#[cfg(not(all(target_arch = "x86_64", target_os = "linux")))]
fn detect() -> bool {
    false
}

/// One product of the hardware against the emulation, with a partial last step: where the
/// instructions are not what this module takes them for, the pairs path keeps `VDPBF16PS`.
#[cfg(all(target_arch = "x86_64", target_os = "linux"))]
fn self_check() -> bool {
    let kc = 2 * STEP + 5;
    let (a, b) = probe(kc);
    let (got, want) = (
        probe_product(&mut Hardware, kc, &a, &b),
        probe_product(&mut Emulated::default(), kc, &a, &b),
    );
    let agree = got
        .iter()
        .zip(&want)
        .all(|(g, w)| (g - w).abs() <= 1e-4 * (1.0 + w.abs()));
    if !agree {
        eprintln!("usv-vision: AMX's products differ from the emulated ones: bf16 runs VDPBF16PS");
    }
    agree
}

#[cfg(not(all(target_arch = "x86_64", target_os = "linux")))]
fn self_check() -> bool {
    false
}

/// Small exact values: weights `[ceil(kc/16)][MR][16]` pairs, a pixel panel `[kc][NR]`.
#[cfg(all(target_arch = "x86_64", target_os = "linux"))]
fn probe(kc: usize) -> (Vec<u32>, Vec<u32>) {
    let value = |i: usize| ((i * 37 % 17) as f32 - 8.0) / 8.0;
    let pair = |i: usize| super::pairs::pair(value(2 * i), value(2 * i + 1));
    let a = (0..kc.div_ceil(STEP) * STEP * MR)
        .map(|i| {
            if (i % STEP) + i / (STEP * MR) * STEP < kc {
                pair(i)
            } else {
                0
            }
        })
        .collect();
    let b = (0..kc * NR).map(|i| pair(i + 3)).collect();
    (a, b)
}

#[cfg(all(target_arch = "x86_64", target_os = "linux"))]
fn probe_product(unit: &mut impl Tiles, kc: usize, a: &[u32], b: &[u32]) -> Vec<f32> {
    let mut c = vec![0f32; MR * NR];
    let bias = [0.5f32; MR];
    // SAFETY: `available`'s detection passed for the hardware; the buffers hold the tile.
    unsafe {
        with_tiles(unit, |unit| {
            tile(
                unit,
                kc,
                a,
                b,
                (c.as_mut_ptr(), NR),
                (MR, NR),
                Start::Bias(&bias),
                Activation::Identity,
            )
        })
    };
    c
}

/// Multiply-adds times two of one step of [`peak_chains`]: three tile products.
pub(super) const PEAK_FLOP_PER_STEP: usize = 3 * MR * 16 * 2 * STEP * 2;

/// `steps` times the kernel's three tile products on tiles that stay in registers, nothing
/// loaded or stored: the peak the kernel's rate is quoted against (`conv::peak`).
///
/// # Safety
/// [`available`].
#[cfg(target_arch = "x86_64")]
pub(super) unsafe fn peak_chains(steps: usize) {
    // SAFETY: the caller's contract; the configured tiles start zeroed.
    unsafe {
        with_tiles(&mut Hardware, |unit| {
            for _ in 0..steps {
                for (&acc, &pix) in C.iter().zip(&B) {
                    unit.dot(acc, A, pix);
                }
            }
        })
    }
}

/// The pairs kernel's weights (`[panel][kp][MR]` pairs, [`super::pairs::pack_panels`]) as
/// weight tiles: `[panel][ceil(kp / 16)][MR][16]`, a tile row 16 consecutive pairs of one
/// output channel, pairs past `kp` zero.
pub(super) fn pack_weights(pairs: &[u32], kp: usize) -> Vec<u32> {
    let steps = kp.div_ceil(STEP);
    let panels = pairs.len() / (kp * MR).max(1);
    let mut tiles = vec![0u32; panels * steps * MR * STEP];
    for (dst, src) in tiles
        .chunks_exact_mut(steps * MR * STEP)
        .zip(pairs.chunks_exact(kp * MR))
    {
        for (t, row) in src.chunks_exact(MR).enumerate() {
            for (m, &p) in row.iter().enumerate() {
                dst[(t / STEP * MR + m) * STEP + t % STEP] = p;
            }
        }
    }
    tiles
}

/// The tile unit a call's tiles run on.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(super) enum Unit {
    /// The CPU's own ([`available`]).
    Hardware,
    /// The emulation, on the calling thread's own state (tests of the paths on any CPU).
    #[cfg(test)]
    Emulated,
}

#[cfg(test)]
thread_local! {
    static EMULATED: std::cell::RefCell<Emulated> = std::cell::RefCell::new(Emulated::default());
}

thread_local! {
    /// How many [`Unit::begin`]s on this thread await their [`Unit::end`]: a task that waits
    /// inside another (a pool's stolen work) must not release the tiles the outer one uses.
    static BEGUN: std::cell::Cell<usize> = const { std::cell::Cell::new(0) };
}

impl Unit {
    /// Loads the kernel's configuration on this thread, where no earlier `begin` has: before
    /// its first [`Unit::tile`].
    ///
    /// # Safety
    /// For [`Unit::Hardware`], [`available`]; nothing else configures this thread's tiles
    /// until the matching [`Unit::end`].
    pub(super) unsafe fn begin(self) {
        if BEGUN.replace(BEGUN.get() + 1) > 0 {
            return;
        }
        let cfg = TileConfig::kernel();
        // SAFETY: the caller's contract.
        match self {
            #[cfg(target_arch = "x86_64")]
            Unit::Hardware => unsafe { Hardware.configure(&cfg) },
            #[cfg(not(target_arch = "x86_64"))]
            Unit::Hardware => unreachable!("AMX is x86-64's"),
            #[cfg(test)]
            Unit::Emulated => EMULATED.with_borrow_mut(|e| unsafe { e.configure(&cfg) }),
        }
    }

    /// Releases this thread's tiles at the last [`Unit::begin`]'s end.
    ///
    /// # Safety
    /// After [`Unit::begin`] on this thread.
    pub(super) unsafe fn end(self) {
        let left = BEGUN.get() - 1;
        BEGUN.set(left);
        if left > 0 {
            return;
        }
        // SAFETY: the caller's contract.
        match self {
            #[cfg(target_arch = "x86_64")]
            Unit::Hardware => unsafe { Hardware.release() },
            #[cfg(not(target_arch = "x86_64"))]
            Unit::Hardware => unreachable!("AMX is x86-64's"),
            #[cfg(test)]
            Unit::Emulated => EMULATED.with_borrow_mut(|e| unsafe { e.release() }),
        }
    }

    /// [`Unit::begin`], and [`Unit::end`] when the guard drops.
    ///
    /// # Safety
    /// As [`Unit::begin`].
    pub(super) unsafe fn begun(self) -> Begun {
        // SAFETY: the caller's contract.
        unsafe { self.begin() };
        Begun(self, std::marker::PhantomData)
    }

    /// [`tile`] on this unit.
    ///
    /// # Safety
    /// Between [`Unit::begin`] and [`Unit::end`] on this thread; [`tile`]'s contract.
    #[allow(clippy::too_many_arguments)]
    #[inline]
    pub(super) unsafe fn tile(
        self,
        kc: usize,
        a: &[u32],
        b: &[u32],
        c: (*mut f32, usize),
        shape: (usize, usize),
        start: Start,
        act: Activation,
    ) {
        // SAFETY: the caller's contract.
        match self {
            #[cfg(target_arch = "x86_64")]
            Unit::Hardware => unsafe { tile(&mut Hardware, kc, a, b, c, shape, start, act) },
            #[cfg(not(target_arch = "x86_64"))]
            Unit::Hardware => unreachable!("AMX is x86-64's"),
            #[cfg(test)]
            Unit::Emulated => {
                EMULATED.with_borrow_mut(|e| unsafe { tile(e, kc, a, b, c, shape, start, act) })
            }
        }
    }
}

/// A thread's tiles configured by [`Unit::begun`], released as it drops (on this thread: a
/// raw pointer's marker keeps it from being sent).
pub(super) struct Begun(Unit, std::marker::PhantomData<*const ()>);

impl Drop for Begun {
    fn drop(&mut self) {
        // SAFETY: made by `Unit::begun` on this thread, which it never leaves.
        unsafe { self.0.end() }
    }
}

/// A call's weight tiles ([`pack_weights`]) on the unit that runs them.
#[derive(Clone, Copy)]
pub(super) struct Weights<'a> {
    /// The unit.
    pub(super) unit: Unit,
    /// `[panel][ceil(kp / 16)][MR][16]` pairs.
    pub(super) tiles: &'a [u32],
    /// Pairs of the whole reduction.
    pub(super) kp: usize,
}

impl Weights<'_> {
    /// [`tile`] for weight panel `panel` over the pairs `t0 .. t0 + kc` (`t0` a multiple of 16).
    ///
    /// # Safety
    /// As [`Unit::tile`].
    #[allow(clippy::too_many_arguments)]
    #[inline]
    pub(super) unsafe fn tile(
        self,
        panel: usize,
        (t0, kc): (usize, usize),
        b: &[u32],
        c: (*mut f32, usize),
        shape: (usize, usize),
        start: Start,
        act: Activation,
    ) {
        debug_assert_eq!(t0 % STEP, 0);
        let step = STEP * MR;
        let first = panel * self.kp.div_ceil(STEP) + t0 / STEP;
        let a = &self.tiles[first * step..][..kc.div_ceil(STEP) * step];
        // SAFETY: the caller's contract.
        unsafe { self.unit.tile(kc, a, b, c, shape, start, act) }
    }
}

/// Runs `body` with the kernel's tile configuration loaded, released after.
///
/// # Safety
/// The unit's instructions run here ([`available`] for [`Hardware`]).
pub(super) unsafe fn with_tiles<U: Tiles, R>(unit: &mut U, body: impl FnOnce(&mut U) -> R) -> R {
    let cfg = TileConfig::kernel();
    // SAFETY: the caller's contract.
    unsafe {
        unit.configure(&cfg);
        let r = body(unit);
        unit.release();
        r
    }
}

/// One tile, `rows x cols` of at most `MR x NR`: `C (+)= A^T B` over `kc` pairs, `act` applied
/// to the sums, as [`super::pairs::tile`] computes it. `a` holds the panel's weight tiles from
/// the block's first pair ([`pack_weights`]: `ceil(kc / 16)` of `MR x 16`), `b` the pixel
/// panel (`kc` rows of `NR` pairs). The sums start from a staging copy of the bias or of `C`
/// and end there, where the activation is applied.
///
/// # Safety
/// Inside [`with_tiles`]; `c` valid for `rows` rows of `cols` floats, `ldc` apart; a bias holds
/// `MR` values.
#[allow(clippy::too_many_arguments)]
pub(super) unsafe fn tile<U: Tiles>(
    unit: &mut U,
    kc: usize,
    a: &[u32],
    b: &[u32],
    (c, ldc): (*mut f32, usize),
    (rows, cols): (usize, usize),
    start: Start,
    act: Activation,
) {
    let steps = kc.div_ceil(STEP);
    assert!(a.len() >= steps * MR * STEP && b.len() >= kc * NR && rows <= MR && cols <= NR);
    let stride = NR * size_of::<f32>();
    let mut sums = [0f32; MR * NR];
    // SAFETY: the caller's contract bounds `c`; every tile load and store stays in `sums`,
    // `a`, `b` or `tail` (asserted sizes; a partial last step's rows come from `tail`).
    unsafe {
        match start {
            Start::Bias(bias) => {
                for (row, &v) in sums.chunks_exact_mut(NR).zip(bias) {
                    row.fill(v);
                }
            }
            Start::Accumulate => {
                for r in 0..rows {
                    std::ptr::copy_nonoverlapping(
                        c.add(r * ldc),
                        sums.as_mut_ptr().add(r * NR),
                        cols,
                    );
                }
            }
        }
        let base = sums.as_mut_ptr();
        for (j, &t) in C.iter().enumerate() {
            unit.load(t, base.add(16 * j) as *const u8, stride);
        }
        // Only a partial last step's rows are copied, into zeros.
        let mut tail;
        for s in 0..steps {
            unit.load(A, a.as_ptr().add(s * MR * STEP) as *const u8, STEP * 4);
            let left = kc - s * STEP;
            let rows_b = if left >= STEP {
                b.as_ptr().add(s * STEP * NR)
            } else {
                tail = [0u32; STEP * NR];
                tail[..left * NR].copy_from_slice(&b[s * STEP * NR..][..left * NR]);
                tail.as_ptr()
            };
            for (j, &t) in B.iter().enumerate() {
                unit.load(t, rows_b.add(16 * j) as *const u8, NR * 4);
            }
            for (&acc, &pix) in C.iter().zip(&B) {
                unit.dot(acc, A, pix);
            }
        }
        for (j, &t) in C.iter().enumerate() {
            unit.store(t, base.add(16 * j) as *mut u8, stride);
        }
        for r in 0..rows {
            let row = &mut sums[r * NR..][..cols];
            act.apply(row);
            std::ptr::copy_nonoverlapping(row.as_ptr(), c.add(r * ldc), cols);
        }
    }
}
