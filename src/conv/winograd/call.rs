//! A call of Winograd's form: tasks of one panel of tiles x a group of output channels, the
//! input transformed per task or, where groups share panels, once for all of them (or, for a
//! lazy layer's wide weights on a small map, tasks of a group of output channels over all the
//! panels); the 36 point GEMMs per block of the reduction; the output transform with bias and
//! activation.

use std::cell::RefCell;
use std::ops::Range;

use rayon::prelude::*;

use crate::conv::pack::Prologue;
use crate::conv::tiles::Rows;
use crate::conv::{Activation, Geometry, OutPtr, PackedConv, kernel, winograd};

/// Input channels of one block of a Winograd reduction: the block's transformed input, 36
/// points x 128 channels x one panel of tiles (884 KiB with 48 tiles), stays in the L2 cache.
const KC: usize = 128;
/// Input channels of a block where a task has at most [`FEW_OUTPUTS`] output channels and
/// the layer at least as many input channels: its transformed outputs are few, and the
/// smaller input block keeps both in L2 (measured on yolov5s's and the generator's layers,
/// BENCHMARKS.md); where they are many, re-reading them for each block costs more.
const KC_FEW_OUTPUTS: usize = 32;
/// See [`KC_FEW_OUTPUTS`].
const FEW_OUTPUTS: usize = 64;
/// Output channels, in panels, of one task: its transformed outputs (as large as the input
/// block with 8-channel panels) share the L2 cache with that block.
const GROUP_PANELS: usize = 16;
/// The most bytes of a call's transformed input made once for all its tasks: a quarter of
/// the L3 cache of the CPUs measured, where a weights-outer call's tasks each read it again.
/// Held for the next call, so larger ones would raise the peak memory (BENCHMARKS.md).
const SHARED_BYTES: usize = 8 << 20;
/// Panels of tiles from which a lazy layer's call transforms its weights once, not once a
/// panel ([`Order::TilesOuter`] with [`Plan::at_call`], or [`Order::WeightsOuter`]).
const AT_CALL_PANELS: usize = 2;
/// Output-channel panels of a weights-outer task, at most: their transformed block, the
/// block of one panel of tiles and their transformed outputs for it share the L2 cache.
const WEIGHTS_OUTER_PANELS: usize = 4;
/// Input channels of a weights-outer block.
const KC_WEIGHTS_OUTER: usize = 32;

thread_local! {
    /// Each thread's buffers (transformed input, transformed output, the weight panels
    /// transformed at use: one, or a weights-outer task's group).
    static BUFFERS: RefCell<[Vec<f32>; 3]> = const { RefCell::new([Vec::new(), Vec::new(), Vec::new()]) };
    /// The calling thread's transformed input shared by a call's tasks.
    static SHARED_INPUT: RefCell<Vec<f32>> = const { RefCell::new(Vec::new()) };
}

/// The order of a call's loops.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(in crate::conv) enum Order {
    /// Tasks of one panel of tiles x a group of output channels, the weights streamed (held
    /// transformed, or a lazy layer's transformed by each task for the single panel of a
    /// small map).
    TilesOuter,
    /// Tasks of one group of output channels over every panel of tiles, for a lazy layer
    /// on several panels: each block of its weights transformed once, in L2, while all the
    /// panels multiply by it, the input transformed once for all the tasks. Transformed once
    /// per call instead, its weights (four times the direct ones) would go out to memory
    /// and back.
    WeightsOuter,
}

/// How a call splits its work.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(in crate::conv) struct Plan {
    /// Panels of `nr` tiles.
    pub panels: usize,
    /// Groups of output-channel panels (tasks: `panels x groups`, or `groups` in the
    /// weights-outer order).
    pub groups: usize,
    /// Output-channel panels of a group (the last may have fewer).
    pub per_group: usize,
    /// Input channels of a reduction block (the last may have fewer).
    pub kc_max: usize,
    /// Whether the input is transformed once for all the groups (several groups, and the
    /// whole transformed input within [`SHARED_BYTES`], or the weights-outer order) rather
    /// than by each task.
    pub share: bool,
    /// The order of the loops.
    pub order: Order,
    /// Whether a lazy layer's weights are transformed once for the call, before its tasks.
    pub at_call: bool,
}

impl Plan {
    /// The plan for `n_tiles` tiles, `c_in -> c_out` channels and the kernel's `(mr, nr)`
    /// tile, on the current thread pool, the weights `lazy` (transformed at use) or held: at
    /// least two tasks a thread where the channels allow.
    pub(in crate::conv) fn new(
        n_tiles: usize,
        c_in: usize,
        c_out: usize,
        (mr, nr): (usize, usize),
        lazy: bool,
    ) -> Plan {
        let panels = n_tiles.div_ceil(nr);
        let co_panels = c_out.div_ceil(mr);
        let want = 2 * rayon::current_num_threads();
        // A lazy layer on several panels: its weights transformed once, either for the whole
        // call (written out and read by each panel's tasks) or a block at a time in the
        // weights-outer order (the transformed input read by each group's task instead),
        // whichever moves fewer bytes through memory.
        let several = lazy && panels >= AT_CALL_PANELS;
        #[cfg(test)]
        let several = several && !tests::PER_TASK.get();
        let outer_per_group = co_panels.div_ceil(want).clamp(1, WEIGHTS_OUTER_PANELS);
        let outer_groups = co_panels.div_ceil(outer_per_group);
        // The transformed input shared by a call's tasks, in blocks of `kc_max` channels (the
        // last one padded), and the lazy weights transformed whole.
        let kc_max_for = |kc: usize| c_in.div_ceil(c_in.div_ceil(kc));
        let v_bytes = |kc_max: usize| {
            panels * c_in.div_ceil(kc_max) * winograd::POINTS * kc_max * nr * size_of::<f32>()
        };
        let u_bytes = co_panels * mr * winograd::POINTS * c_in * size_of::<f32>();
        let outer_kc = kc_max_for(KC_WEIGHTS_OUTER);
        // The weights-outer order weighed on the input as one block (no padding).
        let outer_v = v_bytes(c_in);
        if several && outer_v * outer_groups <= u_bytes * (panels + 1) && outer_v <= SHARED_BYTES {
            return Plan {
                panels,
                groups: outer_groups,
                per_group: outer_per_group,
                kc_max: outer_kc,
                share: true,
                order: Order::WeightsOuter,
                at_call: false,
            };
        }
        let groups = want
            .div_ceil(panels)
            .max(co_panels.div_ceil(GROUP_PANELS))
            .clamp(1, co_panels);
        let per_group = co_panels.div_ceil(groups);
        let groups = co_panels.div_ceil(per_group);
        let few = per_group * mr <= FEW_OUTPUTS && c_in >= FEW_OUTPUTS;
        #[cfg(test)]
        let few = few && !tests::PER_TASK.get();
        let kc_max = kc_max_for(if few { KC_FEW_OUTPUTS } else { KC });
        let share = groups > 1 && v_bytes(kc_max) <= SHARED_BYTES;
        #[cfg(test)]
        let share = share && !tests::PER_TASK.get();
        Plan {
            panels,
            groups,
            per_group,
            kc_max,
            share,
            order: Order::TilesOuter,
            at_call: several,
        }
    }
}

impl PackedConv {
    /// [`Self::compute`] by Winograd's F(4x4, 3x3), with the weights transformed at load time
    /// or, in the lazy form, from the direct ones at the call ([`Plan`]: a panel at a time in
    /// each task, once for the whole call, or a block at a time in the weights-outer order):
    /// tasks of one panel of tiles x a group of output channels, or of a group over all the
    /// panels; per block of input channels, the block's tiles are transformed (by the task, or
    /// once for all the groups before the tasks start), then the 36 point GEMMs accumulate into
    /// the group's transformed outputs, which the last step transforms into the image with bias
    /// and activation.
    ///
    /// # Safety
    /// As for [`Self::compute`].
    pub(in crate::conv) unsafe fn compute_winograd(
        &self,
        x: &[f32],
        g: &Geometry,
        prologue: Option<Prologue>,
        (out, adding): (*mut f32, bool),
    ) {
        let whole = Rows::whole(g.h);
        let tile_rows = 0..winograd::tiles(g.h, g.w).0;
        // SAFETY: the caller's contract, for the whole image.
        unsafe {
            self.compute_winograd_rows((x, whole), g, prologue, (out, whole, adding), tile_rows)
        }
    }

    /// [`Self::compute_winograd`] on the tile rows `tile_rows` of the image alone, from a
    /// buffer of the input's rows `held` into one of the output's rows `into`: each tile's
    /// values are those of the whole image's call, bit for bit (its transforms read the same
    /// rows, its GEMMs sum in the same order).
    ///
    /// # Safety
    /// `x` must hold the rows `held` of `g`'s input, every row those tiles read inside the
    /// image among them; `out` be valid for writes (and reads, with `adding`) of the rows
    /// `into` of the output, those tiles' rows inside the image among them.
    pub(in crate::conv) unsafe fn compute_winograd_rows(
        &self,
        (x, held): (&[f32], Rows),
        g: &Geometry,
        prologue: Option<Prologue>,
        (out, into, adding): (*mut f32, Rows, bool),
        tile_rows: Range<usize>,
    ) {
        use winograd::POINTS;
        let (h, w) = (g.h, g.w);
        let (mr, nr) = kernel::tile(self.isa);
        let tw = winograd::tiles(h, w).1;
        let first_tile = tile_rows.start * tw;
        let n_tiles = tile_rows.len() * tw;
        let c_in = self.c_in;
        let plan = Plan::new(n_tiles, c_in, self.c_out, (mr, nr), self.winograd.is_none());
        let Plan {
            panels,
            groups,
            per_group,
            kc_max,
            share,
            order,
            at_call,
        } = plan;
        let at_call = at_call.then(|| self.weights_at_call());
        let u = self.winograd.as_deref().or(at_call.as_deref());
        let co_panels = self.c_out.div_ceil(mr);
        // One panel's transformed input for one block of the reduction.
        let block = POINTS * kc_max * nr;
        let blocks = c_in.div_ceil(kc_max);
        // A panel's runs (at most 48 tiles, so at most 48 runs) and its tiles: a last, partial
        // panel's GEMMs run only the vectors its tiles fill.
        let tiles_of = |pn: usize| nr.min(n_tiles - pn * nr);
        let panel = |pn: usize| {
            let (t0, tiles) = (pn * nr, tiles_of(pn));
            let mut runs = [winograd::Run::default(); 64];
            let mut n_runs = 0;
            for run in winograd::runs(tw, first_tile + t0, tiles) {
                runs[n_runs] = run;
                n_runs += 1;
            }
            (runs, n_runs, tiles)
        };
        // Lanes of no tile (a last, partial panel) hold whatever an earlier call left: finite,
        // lane-independent in the GEMMs, and never transformed back.
        let transform = |runs: &[winograd::Run], b: usize, v: &mut [f32]| {
            let k0 = b * kc_max;
            let kc = kc_max.min(c_in - k0);
            winograd::transform_input((x, held), (h, w), runs, (k0, kc), nr, self.isa, prologue, v);
        };
        let groups_of = |grp: usize| (grp * per_group, ((grp + 1) * per_group).min(co_panels));
        // One point's GEMM of a block: `kc` channels of the weight panel `i` of the group from
        // `i0` (its operand `a`, the next one's to fetch) times the panel's transformed input
        // `v`, into that panel's rows of the group's transformed outputs `m`.
        let gemm = |(point, i, i0, m_rows): (usize, usize, usize, usize),
                    (k0, kc): (usize, usize),
                    a: (&[f32], *const f32),
                    v: &[f32],
                    (m, tiles): (&mut [f32], usize)| {
            const ZERO: [f32; 8] = [0.0; 8];
            let start = if k0 == 0 {
                kernel::Start::Bias(&ZERO[..mr])
            } else {
                kernel::Start::Accumulate
            };
            let b = &v[point * nr..][..(kc - 1) * POINTS * nr + nr];
            let at = (point * m_rows + (i - i0) * mr) * nr;
            assert!(m.len() >= at + mr * nr);
            // SAFETY: the tile lies inside `m` (checked); the ISA was checked when the weights
            // were packed.
            unsafe {
                let c = m.as_mut_ptr().add(at);
                kernel::run(
                    self.isa,
                    kc,
                    a,
                    (b, POINTS * nr),
                    (c, nr),
                    tiles,
                    start,
                    Activation::Identity,
                );
            }
        };
        let out_ptr = OutPtr(out);
        // The group's transformed outputs `m` back into the image under a panel's runs.
        let transform_output = |m: &[f32], (i0, i1): (usize, usize), runs: &[winograd::Run]| {
            let co0 = i0 * mr;
            let rows = (i1 * mr).min(self.c_out) - co0;
            let image = winograd::OutImage {
                ptr: out_ptr.get(),
                h,
                w,
                held: into,
                adding,
            };
            // SAFETY: `out` holds the rows of these tiles (the caller's contract); this
            // task owns its tiles of channels co0 .. co0 + rows.
            unsafe {
                winograd::transform_output(
                    m,
                    (i1 - i0) * mr,
                    nr,
                    runs,
                    (co0, rows),
                    &self.bias[co0..],
                    self.activation,
                    self.isa,
                    image,
                )
            };
        };
        // A shared transform is made in a buffer of the calling thread.
        crate::conv::with_held(&SHARED_INPUT, |all| {
            let shared = share.then(|| {
                all.resize(all.len().max(panels * blocks * block), 0.0);
                all[..panels * blocks * block]
                    .par_chunks_mut(block)
                    .enumerate()
                    .for_each(|(unit, v)| {
                        let (runs, n_runs, _) = panel(unit / blocks);
                        transform(&runs[..n_runs], unit % blocks, v)
                    });
                &all[..panels * blocks * block]
            });
            if order == Order::WeightsOuter {
                let shared = shared.expect("a weights-outer call shares its transformed input");
                // A task: a group of lazy weight panels, each block of them transformed once
                // and kept in L2 while every panel of tiles multiplies by it.
                (0..groups).into_par_iter().for_each(|grp| {
                    let (i0, i1) = groups_of(grp);
                    let m_rows = (i1 - i0) * mr;
                    let per_panel = POINTS * m_rows * nr;
                    BUFFERS.with_borrow_mut(|[_, m, group_u]| {
                        m.resize(m.len().max(panels * per_panel + 16), 0.0);
                        group_u.resize(group_u.len().max(per_group * POINTS * kc_max * mr), 0.0);
                        for b in 0..blocks {
                            let k0 = b * kc_max;
                            let kc = kc_max.min(c_in - k0);
                            let one = POINTS * kc * mr;
                            for i in i0..i1 {
                                self.transform_lazy_panel(
                                    i,
                                    (k0, kc),
                                    &mut group_u[(i - i0) * one..],
                                );
                            }
                            for pn in 0..panels {
                                let tiles = tiles_of(pn);
                                let v = &shared[(pn * blocks + b) * block..][..block];
                                let m = &mut m[pn * per_panel..][..per_panel + 16];
                                // The next panel's block (the next block's first panel after
                                // the last), asked for into L2 a point's share at a time.
                                let next = match (pn + 1 < panels, b + 1 < blocks) {
                                    (true, _) => Some(((pn + 1) * blocks + b) * block),
                                    (false, true) => Some((b + 1) * block),
                                    (false, false) => None,
                                };
                                let part = block / POINTS;
                                for point in 0..POINTS {
                                    if let Some(next) = next {
                                        let p = shared[next + point * part..].as_ptr();
                                        let bytes = part * size_of::<f32>();
                                        kernel::prefetch::<{ kernel::INTO_L2 }>(p, bytes);
                                    }
                                    for i in i0..i1 {
                                        let a = &group_u[(i - i0) * one + point * kc * mr..];
                                        let a = (&a[..kc * mr], std::ptr::null());
                                        gemm((point, i, i0, m_rows), (k0, kc), a, v, (m, tiles));
                                    }
                                }
                            }
                        }
                        for pn in 0..panels {
                            let (runs, n_runs, _) = panel(pn);
                            let m = &m[pn * per_panel..][..per_panel + 16];
                            transform_output(m, (i0, i1), &runs[..n_runs]);
                        }
                    });
                });
                return;
            }
            (0..panels * groups).into_par_iter().for_each(|task| {
                let (pn, grp) = (task / groups, task % groups);
                let (i0, i1) = groups_of(grp);
                let (runs, n_runs, tiles) = panel(pn);
                let runs = &runs[..n_runs];
                let m_rows = (i1 - i0) * mr;
                BUFFERS.with_borrow_mut(|[v, m, panel_u]| {
                    v.resize(v.len().max(block), 0.0);
                    m.resize(m.len().max(POINTS * m_rows * nr + 16), 0.0);
                    let mut k0 = 0;
                    while k0 < c_in {
                        let kc = kc_max.min(c_in - k0);
                        let v: &[f32] = match shared {
                            Some(all) => &all[(pn * blocks + k0 / kc_max) * block..][..block],
                            None => {
                                transform(runs, k0 / kc_max, v);
                                v
                            }
                        };
                        let mut gemm = |point: usize, i: usize, a: (&[f32], *const f32)| {
                            gemm((point, i, i0, m_rows), (k0, kc), a, v, (&mut m[..], tiles))
                        };
                        match u {
                            // Each point's block of inputs stays in L1 while the weights stream.
                            Some(u) => {
                                let at = |i: usize, point: usize| {
                                    ((i * POINTS + point) * c_in + k0) * mr
                                };
                                for point in 0..POINTS {
                                    for i in i0..i1 {
                                        let a = &u[at(i, point)..][..kc * mr];
                                        // The next GEMM's weights, fetched as these run.
                                        let next = match (i + 1 < i1, point + 1 < POINTS) {
                                            (true, _) => Some(at(i + 1, point)),
                                            (false, true) => Some(at(i0, point + 1)),
                                            (false, false) => None,
                                        };
                                        let next = kernel::ahead(u, next);
                                        gemm(point, i, (a, next));
                                    }
                                }
                            }
                            // A panel's weights, transformed, stay in L2 for its 36 GEMMs.
                            None => {
                                panel_u.resize(POINTS * kc_max * mr, 0.0);
                                for i in i0..i1 {
                                    self.transform_lazy_panel(i, (k0, kc), panel_u);
                                    for point in 0..POINTS {
                                        let a = &panel_u[point * kc * mr..][..kc * mr];
                                        gemm(point, i, (a, std::ptr::null()));
                                    }
                                }
                            }
                        }
                        k0 += kc;
                    }
                    transform_output(m, (i0, i1), runs);
                });
            });
        });
    }
}

#[cfg(test)]
pub(in crate::conv) mod tests {
    use std::cell::Cell;

    thread_local! {
        /// Makes this thread's calls transform their input in each task, in blocks of
        /// [`super::KC`] channels, tiles outer (the reference of the tests in
        /// `conv::tests::winograd`).
        pub(in crate::conv) static PER_TASK: Cell<bool> = const { Cell::new(false) };
    }
}
