//! AMX's tile multiply for the bf16 pairs path: `TDPBF16PS` multiplies a tile of 8 rows of
//! 16 weight pairs by a tile of 16 pixel-pair rows into 8 x 16 f32 sums, the work of 64
//! `VDPBF16PS` in one instruction. The pairs kernel's tile (`MR x NR` = 8 x 48, over `kc`
//! pairs) keeps its shape: three accumulator tiles side by side, one weight tile and three
//! pixel tiles a step of 16 pairs. The pixel panels are the pairs kernel's own, already in the
//! pair order the tile unit reads (a row of 48 pixel pairs per pair of the reduction); the
//! weights are laid out again once, a tile's rows each holding 16 consecutive pairs
//! ([`pack_weights`]).
//!
//! The tile instructions are issued through [`Tiles`]: [`Hardware`] by `asm!`, and in tests an
//! emulation of the same instructions, with the architecture's shape rules, so that the
//! layout, strides and configuration are checked on CPUs without AMX too.

use super::Activation;
use super::kernel::Start;
use super::pairs::{MR, NR};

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

impl Unit {
    /// Loads the kernel's configuration on this thread: before its first [`Unit::tile`].
    ///
    /// # Safety
    /// For [`Unit::Hardware`], [`available`]; nothing else configures this thread's tiles
    /// until [`Unit::end`].
    pub(super) unsafe fn begin(self) {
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

    /// Releases this thread's tiles.
    ///
    /// # Safety
    /// After [`Unit::begin`] on this thread.
    pub(super) unsafe fn end(self) {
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
        let mut tail = [0u32; STEP * NR];
        for s in 0..steps {
            unit.load(A, a.as_ptr().add(s * MR * STEP) as *const u8, STEP * 4);
            let left = kc - s * STEP;
            let rows_b = if left >= STEP {
                b.as_ptr().add(s * STEP * NR)
            } else {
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

/// The tile instructions in plain Rust, as the architecture defines them (Intel SDM, `TDPBF16PS`:
/// each pair's two products added to the sum one after the other, rounded to nearest; the
/// shapes' rules as faults, here panics).
pub(super) struct Emulated {
    cfg: Option<TileConfig>,
    tiles: [[u8; 1024]; 8],
}

impl Default for Emulated {
    fn default() -> Self {
        Emulated {
            cfg: None,
            tiles: [[0; 1024]; 8],
        }
    }
}

impl Emulated {
    fn shape(&self, t: u8) -> (usize, usize) {
        let cfg = self
            .cfg
            .as_ref()
            .expect("tile instruction before LDTILECFG");
        let (rows, colsb) = (
            cfg.rows[t as usize] as usize,
            cfg.colsb[t as usize] as usize,
        );
        assert!(rows > 0 && colsb > 0, "tile {t} is not configured");
        (rows, colsb)
    }

    fn f32_at(&self, t: u8, row: usize, col: usize) -> f32 {
        let at = row * 64 + 4 * col;
        f32::from_le_bytes(self.tiles[t as usize][at..at + 4].try_into().unwrap())
    }

    fn bf16_at(&self, t: u8, row: usize, i: usize) -> f32 {
        let at = row * 64 + 2 * i;
        let bits = u16::from_le_bytes(self.tiles[t as usize][at..at + 2].try_into().unwrap());
        f32::from_bits(u32::from(bits) << 16)
    }
}

impl Tiles for Emulated {
    unsafe fn configure(&mut self, cfg: &TileConfig) {
        assert_eq!(cfg.palette, 1, "palette 1 is the only one with tiles");
        assert!(cfg.reserved.iter().all(|&b| b == 0) && cfg.start_row == 0);
        for t in 0..16 {
            let (rows, colsb) = (cfg.rows[t] as usize, cfg.colsb[t] as usize);
            assert!(
                t < 8 || (rows == 0 && colsb == 0),
                "palette 1 has eight tiles"
            );
            assert!(
                rows <= 16 && colsb <= 64 && colsb % 4 == 0,
                "tile {t}: {rows} x {colsb}"
            );
            assert_eq!(rows == 0, colsb == 0, "tile {t}: {rows} x {colsb}");
        }
        self.cfg = Some(*cfg);
        self.tiles = [[0; 1024]; 8];
    }

    unsafe fn load(&mut self, t: u8, p: *const u8, stride: usize) {
        let (rows, colsb) = self.shape(t);
        for r in 0..rows {
            // SAFETY: the caller's contract.
            let src = unsafe { std::slice::from_raw_parts(p.add(r * stride), colsb) };
            self.tiles[t as usize][r * 64..][..colsb].copy_from_slice(src);
        }
    }

    unsafe fn store(&mut self, t: u8, p: *mut u8, stride: usize) {
        let (rows, colsb) = self.shape(t);
        for r in 0..rows {
            let src = &self.tiles[t as usize][r * 64..][..colsb];
            // SAFETY: the caller's contract.
            unsafe { std::ptr::copy_nonoverlapping(src.as_ptr(), p.add(r * stride), colsb) };
        }
    }

    unsafe fn dot(&mut self, c: u8, a: u8, b: u8) {
        let ((m, n4), (ma, k4), (kb, nb4)) = (self.shape(c), self.shape(a), self.shape(b));
        assert!(c != a && c != b && a != b, "TDPBF16PS takes three tiles");
        assert_eq!(m, ma, "C and A rows");
        assert_eq!(n4, nb4, "C and B bytes per row");
        assert_eq!(k4, 4 * kb, "A's pairs per row and B's rows");
        for row in 0..m {
            for col in 0..n4 / 4 {
                let mut sum = self.f32_at(c, row, col);
                for k in 0..kb {
                    sum += self.bf16_at(a, row, 2 * k) * self.bf16_at(b, k, 2 * col);
                    sum += self.bf16_at(a, row, 2 * k + 1) * self.bf16_at(b, k, 2 * col + 1);
                }
                let at = row * 64 + 4 * col;
                self.tiles[c as usize][at..at + 4].copy_from_slice(&sum.to_le_bytes());
            }
        }
    }

    unsafe fn release(&mut self) {
        self.cfg = None;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn values(len: usize, seed: u32) -> Vec<f32> {
        let mut s = seed;
        (0..len)
            .map(|_| {
                s = s.wrapping_mul(1_664_525).wrapping_add(1_013_904_223);
                ((s >> 8) as f32 / (1u32 << 24) as f32 - 0.5) * 2.0
            })
            .collect()
    }

    /// Pairs, and the values bf16 keeps of them (low half first).
    type Paired = (Vec<u32>, Vec<f32>);

    /// `[kc][MR]` and `[kc][NR]` pairs of random values.
    fn operands(kc: usize, seed: u32) -> (Paired, Paired) {
        let pairs = |v: &[f32]| -> Paired {
            let p: Vec<u32> = v
                .chunks_exact(2)
                .map(|c| super::super::pairs::pair(c[0], c[1]))
                .collect();
            let kept = p
                .iter()
                .flat_map(|&p| [f32::from_bits(p << 16), f32::from_bits(p & 0xffff_0000)])
                .collect();
            (p, kept)
        };
        // Pairs along the reduction: row t of a panel holds (value 2t, value 2t+1) per lane.
        let panel = |width: usize, seed: u32| {
            let v = values(2 * kc * width, seed);
            let mut along = vec![0f32; 2 * kc * width];
            for t in 0..kc {
                for l in 0..width {
                    along[2 * (t * width + l)] = v[(2 * t) * width + l];
                    along[2 * (t * width + l) + 1] = v[(2 * t + 1) * width + l];
                }
            }
            pairs(&along)
        };
        (panel(MR, seed), panel(NR, seed + 1))
    }

    /// The tile on the emulated unit against sums in f64 of the bf16 values: every shape of
    /// partial tile and step, both starts, each activation.
    #[test]
    fn the_tile_kernel_sums_the_pairs_as_the_f64_reference() {
        run_against_reference(&mut Emulated::default(), "emulated");
        if available() {
            println!("AMX: the hardware tile unit ran too");
            #[cfg(target_arch = "x86_64")]
            run_against_reference(&mut Hardware, "hardware");
        } else {
            println!(
                "skipped on the hardware: no AMX-BF16 here; bf16 runs {}",
                bf16_kernel()
            );
        }
    }

    fn run_against_reference(unit: &mut impl Tiles, name: &str) {
        for kc in [1, 15, 16, 17, 40, 64] {
            let ((a, av), (b, bv)) = operands(kc, kc as u32);
            let tiles = pack_weights(&a, kc);
            for (rows, cols) in [(MR, NR), (5, 37), (1, 1), (MR, 17)] {
                for act in [Activation::Identity, Activation::Relu, Activation::Silu] {
                    for accumulate in [false, true] {
                        let ldc = NR + 3;
                        let before = values(MR * ldc, 99);
                        let mut c = before.clone();
                        let bias = values(MR, 7);
                        let start = if accumulate {
                            Start::Accumulate
                        } else {
                            Start::Bias(&bias)
                        };
                        // SAFETY: the emulation, or AMX where `available` said so; `c` holds
                        // `MR` rows `ldc` apart.
                        unsafe {
                            with_tiles(unit, |u| {
                                tile(
                                    u,
                                    kc,
                                    &tiles,
                                    &b,
                                    (c.as_mut_ptr(), ldc),
                                    (rows, cols),
                                    start,
                                    act,
                                )
                            })
                        };
                        for r in 0..MR {
                            for col in 0..ldc {
                                let got = c[r * ldc + col];
                                if r >= rows || col >= cols {
                                    assert_eq!(
                                        got,
                                        before[r * ldc + col],
                                        "{name}: outside the tile"
                                    );
                                    continue;
                                }
                                let mut sum = if accumulate {
                                    before[r * ldc + col]
                                } else {
                                    bias[r]
                                } as f64;
                                let mut size = sum.abs();
                                for t in 0..kc {
                                    for h in 0..2 {
                                        let p = av[2 * (t * MR + r) + h] as f64
                                            * bv[2 * (t * NR + col) + h] as f64;
                                        sum += p;
                                        size += p.abs();
                                    }
                                }
                                let want = match act {
                                    Activation::Identity => sum,
                                    Activation::Relu => sum.max(0.0),
                                    Activation::Silu => sum / (1.0 + (-sum).exp()),
                                };
                                assert!(
                                    (got as f64 - want).abs() <= 1e-5 * (1.0 + size),
                                    "{name}: kc {kc} {rows}x{cols} {act:?} accumulate {accumulate} \
                                     ({r}, {col}): {got} vs {want}"
                                );
                            }
                        }
                    }
                }
            }
        }
    }

    #[test]
    fn weight_tiles_hold_each_channels_consecutive_pairs() {
        let kp = 21;
        let pairs: Vec<u32> = (0..(2 * kp * MR) as u32).map(|i| i + 1).collect();
        let tiles = pack_weights(&pairs, kp);
        let steps = kp.div_ceil(STEP);
        assert_eq!(tiles.len(), 2 * steps * MR * STEP);
        for panel in 0..2 {
            for m in 0..MR {
                for t in 0..steps * STEP {
                    let got = tiles[((panel * steps + t / STEP) * MR + m) * STEP + t % STEP];
                    let want = if t < kp {
                        pairs[(panel * kp + t) * MR + m]
                    } else {
                        0
                    };
                    assert_eq!(got, want, "panel {panel} channel {m} pair {t}");
                }
            }
        }
    }

    #[test]
    fn the_configuration_is_what_ldtilecfg_takes() {
        let cfg = TileConfig::kernel();
        assert_eq!(size_of::<TileConfig>(), 64);
        // SAFETY: plain bytes of a repr(C) struct.
        let bytes: [u8; 64] = unsafe { std::mem::transmute(cfg) };
        assert_eq!(bytes[0], 1, "palette");
        assert_eq!(
            &bytes[16..18],
            &64u16.to_le_bytes(),
            "tile 0's bytes per row"
        );
        assert_eq!(bytes[48 + 4], STEP as u8, "tile 4's rows");
        assert_eq!(bytes[48 + 3], MR as u8, "tile 3's rows");
        let mut unit = Emulated::default();
        // SAFETY: the emulation.
        unsafe { unit.configure(&cfg) };
    }
}
