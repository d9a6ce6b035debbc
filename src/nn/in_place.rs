//! The inference forms that keep a block's activations in one host buffer, on the CPU core:
//! YOLOv5's C3 and Detect decode, DenseNet's dense block; and those that run a block a band of
//! rows at a time, so that its widest maps never exist whole: YOLOv5's first two layers and
//! its C3 on large maps (the generator's bottleneck and refinement: [`super::bands`]; its stem
//! and pool: [`super::conv_pool`]). Each gives what its block's burn operations give (tested
//! against them in the blocks' modules) without the concatenations and copies those make, and
//! `None` off the CPU backend or where a part is not packed, so the block keeps its one burn
//! form for everything else. A core error here is a bug in the block, as it would be in burn's
//! own convolution: it panics.

use std::ops::Range;

use burn::tensor::{Tensor, TensorData};
use rayon::prelude::*;

use crate::conv::{CoreConv, PACKED_FITS};
use crate::cpu::{OutPtr, copy_over_threads, on_core, sigmoid_in_place, with_host_values};

/// One bottleneck of a C3: its two convolutions and whether it adds its input back.
pub type Bottleneck<'a> = (&'a CoreConv, &'a CoreConv, bool);

/// ultralytics' C3, `cv3(cat(m(cv1(x)), cv2(x)))`, with `pair` cv1 and cv2 stacked (see
/// [`super::stack`]): they read the input once, as one convolution whose output is the
/// concatenation cv3 reads, and each bottleneck writes its result back over cv1's channels
/// (NCHW keeps an image's leading channels contiguous), so nothing is concatenated. On large
/// maps the block runs a band of rows at a time ([`csp_in_bands`]).
pub fn csp(
    pair: &CoreConv,
    bottlenecks: &[Option<Bottleneck>],
    cv3: &CoreConv,
    x: &Tensor<4>,
) -> Option<Tensor<4>> {
    if !on_core(x) {
        return None;
    }
    let m: Vec<Bottleneck> = bottlenecks.iter().copied().collect::<Option<_>>()?;
    let [n, _, h, w] = x.dims();
    let (out, oh, ow) = with_host_values(x, |v| {
        csp_in_bands(pair, &m, cv3, v, (n, h, w), CSP_BAND_BYTES)
            .map(|out| (out, h, w))
            .unwrap_or_else(|| csp_whole(pair, &m, cv3, v, (n, h, w)))
    })?;
    Some(Tensor::from_data(
        TensorData::new(out, [n, cv3.c_out(), oh, ow]),
        &x.device(),
    ))
}

/// [`csp`] over the whole map, layer after layer: the output and its size.
fn csp_whole(
    pair: &CoreConv,
    m: &[Bottleneck],
    cv3: &CoreConv,
    x: &[f32],
    (n, h, w): (usize, usize, usize),
) -> (Vec<f32>, usize, usize) {
    let (mut both, h, w) = pair.forward_host(x, n, h, w).expect(PACKED_FITS);
    let hidden = pair.c_out() / 2;
    for image in both.chunks_exact_mut(2 * hidden * h * w) {
        let main = &mut image[..hidden * h * w];
        for (c1, c2, add) in m {
            // Fresh buffers, not zeroed ones: the core writes every value.
            let (mid, _, _) = c1.forward_host(main, 1, h, w).expect(PACKED_FITS);
            if *add {
                c2.forward_image_adding(&mid, h, w, main)
                    .expect(PACKED_FITS);
            } else {
                c2.forward_image(&mid, h, w, main).expect(PACKED_FITS);
            }
        }
    }
    cv3.forward_host(&both, n, h, w).expect(PACKED_FITS)
}

/// Bytes of cv1's and cv2's output that a band of [`csp_in_bands`] holds at most: with the
/// rest a band's layers read and write, a few MiB a core, in its L2 and its share of L3.
/// Measured on yolov5s (BENCHMARKS.md): bands that take the C3 at 160x160 alone gain most;
/// smaller ones, which take the 80x80 blocks too, gain less or lose.
pub const CSP_BAND_BYTES: usize = 2 << 20;

/// The fewest bands [`csp_in_bands`] runs a map in: on fewer, the rows made again and the
/// calls on small bands cost about what the cache saves (measured on yolov5s).
const CSP_LEAST_BANDS: usize = 3;

/// The share of a map's rows, `1 / CSP_REMADE`, that [`csp_in_bands`] makes again at most:
/// each band makes the rows its bottlenecks' 3x3 layers read beyond it, which the bands beside
/// it make too.
const CSP_REMADE: usize = 4;

/// [`csp`] a band of output rows at a time, the bands over threads, so that cv1's and cv2's
/// output, the bottlenecks' maps and Winograd's transformed tiles stay in a core's caches
/// from layer to layer, where over the whole map they go to memory and back between layers
/// on a busy machine. Each band makes the rows of each map that the next layer's rows read,
/// every 3x3 layer on the whole map's 4-row tiles ([`CoreConv::forward_rows`]), so the
/// output is the whole map's, bit for bit. `None` where the block does not run so (a
/// bottleneck's 3x3 layer off Winograd's form, cv1/cv2 or cv3 not pointwise), where the map
/// is under three bands of `band_bytes` of cv1's and cv2's output, or where the rows made
/// again would pass a quarter of the map's.
pub fn csp_in_bands(
    pair: &CoreConv,
    m: &[Bottleneck],
    cv3: &CoreConv,
    x: &[f32],
    (n, h, w): (usize, usize, usize),
    band_bytes: usize,
) -> Option<Vec<f32>> {
    let pointwise = |conv: &CoreConv| conv.packed().geometry(h, w).is_ok_and(|g| g.is_pointwise());
    let hidden = pair.c_out() / 2;
    let fits = pointwise(pair)
        && pointwise(cv3)
        && cv3.c_in() == pair.c_out()
        && x.len() == n * pair.c_in() * h * w
        && !m.is_empty()
        && m.iter().all(|(c1, c2, _)| {
            pointwise(c1)
                && c1.c_in() == hidden
                && c2.c_in() == c1.c_out()
                && c2.c_out() == hidden
                && c2.packed().runs_rows(h, w)
        });
    if !fits {
        return None;
    }
    let bands = CspBand::plan(
        h,
        m.len(),
        band_bytes / (pair.c_out() * w * size_of::<f32>()),
    )?;
    let (c_in, c_out) = (pair.c_in(), cv3.c_out());
    // Not zeroed: the bands' output rows cover every plane's rows.
    let mut out = Vec::<f32>::with_capacity(n * c_out * h * w);
    let at = OutPtr(out.as_mut_ptr());
    // The caller's products (f32 or bf16), which the bands' threads take for their calls.
    let bf16 = crate::cpu::bf16_products();
    for (i, image) in x.chunks_exact(c_in * h * w).enumerate() {
        // SAFETY: image `i`'s output lies in `out`'s capacity.
        let image_out = OutPtr(unsafe { at.get().add(i * c_out * h * w) });
        bands.par_iter().for_each(|band| {
            crate::cpu::with_bf16_products(bf16, || {
                // SAFETY: the band writes its own output rows of image `i`, no other band's.
                unsafe { band.run(pair, m, cv3, image, (h, w), image_out) }
            })
        });
    }
    // SAFETY: the bands' output rows, `0 .. h` one after the other, were written above in
    // every plane of every image.
    unsafe { out.set_len(n * c_out * h * w) };
    Some(out)
}

/// One band of [`csp_in_bands`]: its output rows, the rows each bottleneck's 3x3 layer makes
/// (whole 4-row tiles covering what the next layer reads), and the rows of every map it makes
/// (those the first bottleneck's 3x3 layer reads).
struct CspBand {
    out: Range<usize>,
    tiles: Vec<Range<usize>>,
    made: Range<usize>,
}

impl CspBand {
    /// The bands over an `h`-row map with `bottlenecks` 3x3 layers: as few as hold at most
    /// `rows` rows each, on 4-row tiles and about equal; `None` where that is fewer than
    /// [`CSP_LEAST_BANDS`] or the rows made again pass `1 / CSP_REMADE` of the map's.
    fn plan(h: usize, bottlenecks: usize, rows: usize) -> Option<Vec<CspBand>> {
        let tile = crate::conv::WINOGRAD_TILE;
        let tiles = h.div_ceil(tile);
        let count = tiles.div_ceil((rows / tile).max(1));
        if count < CSP_LEAST_BANDS {
            return None;
        }
        let bands: Vec<CspBand> = (0..count)
            .map(|i| {
                let (t0, t1) = (i * tiles / count, (i + 1) * tiles / count);
                CspBand::new(t0 * tile..(t1 * tile).min(h), bottlenecks, h)
            })
            .collect();
        let made: usize = bands.iter().map(|b| b.made.len()).sum();
        (made * CSP_REMADE <= h * (CSP_REMADE + 1)).then_some(bands)
    }

    fn new(out: Range<usize>, bottlenecks: usize, h: usize) -> CspBand {
        let tile = crate::conv::WINOGRAD_TILE;
        let mut need = out.clone();
        let mut tiles = vec![0..0; bottlenecks];
        for t in tiles.iter_mut().rev() {
            *t = need.start / tile * tile..need.end.next_multiple_of(tile).min(h);
            need = crate::conv::winograd_rows_read(t.clone(), h);
        }
        CspBand {
            out,
            tiles,
            made: need,
        }
    }

    /// The block on the band: from its input image `x` (`[c_in][h][w]`) into the band's rows
    /// of its output image `out` (`[c_out][h][w]`). cv1/cv2 read the band's rows where they lie
    /// in `x` and cv3 writes its rows where they lie in `out`, where the direct paths run them
    /// (`CoreConv::forward_pointwise_planes`); through copies elsewhere.
    ///
    /// # Safety
    /// `out` must be valid for writes of the output image, the band's rows of which no other
    /// thread reads or writes meanwhile.
    unsafe fn run(
        &self,
        pair: &CoreConv,
        m: &[Bottleneck],
        cv3: &CoreConv,
        x: &[f32],
        (h, w): (usize, usize),
        out: OutPtr,
    ) {
        let rows = self.made.len();
        let band = rows * w;
        // Fresh buffers, not zeroed ones: the core writes every value.
        let mut both = Vec::with_capacity(pair.c_out() * band);
        let from = &x[self.made.start * w..];
        // SAFETY: `both`'s capacity holds the pair's planes of the band, which the call writes
        // whole where it returns true.
        let made = unsafe {
            pair.forward_pointwise_planes((from, h * w), band, (both.as_mut_ptr(), band))
        };
        if made.expect(PACKED_FITS) {
            // SAFETY: written whole above.
            unsafe { both.set_len(pair.c_out() * band) };
        } else {
            let mut input = Vec::with_capacity(pair.c_in() * band);
            for plane in x.chunks_exact(h * w) {
                input.extend_from_slice(&plane[self.made.start * w..self.made.end * w]);
            }
            both = pair.forward_host(&input, 1, rows, w).expect(PACKED_FITS).0;
        }
        let main = &mut both[..pair.c_out() / 2 * band];
        for ((c1, c2, add), tiles) in m.iter().zip(&self.tiles) {
            let (mid, _, _) = c1.forward_host(main, 1, rows, w).expect(PACKED_FITS);
            let first = self.made.start;
            c2.forward_rows((&mid, first), (h, w), tiles.clone(), (main, first), *add)
                .expect(PACKED_FITS);
        }
        let skip = (self.out.start - self.made.start) * w;
        let (to, len) = (self.out.start * w, self.out.len() * w);
        // SAFETY: the band's output rows of every plane lie in `out` and are this band's.
        let wrote = unsafe {
            cv3.forward_pointwise_planes((&both[skip..], band), len, (out.get().add(to), h * w))
        };
        if !wrote.expect(PACKED_FITS) {
            let (y, _, _) = cv3.forward_host(&both, 1, rows, w).expect(PACKED_FITS);
            for (c, plane) in y.chunks_exact(band).enumerate() {
                // SAFETY: as above.
                unsafe {
                    let at = out.get().add(c * h * w + to);
                    std::ptr::copy_nonoverlapping(plane[skip..].as_ptr(), at, len)
                };
            }
        }
    }
}

/// Two convolutions, `second(first(x))`, a band of rows at a time where the core's broadcast
/// tiles run both ([`PackedConv::forward_pair`](crate::conv::PackedConv::forward_pair)): the
/// first's output, yolov5s's widest map, is never made whole. `None` off the CPU backend,
/// where either has a prologue, or where the pair does not run in bands.
pub fn pair(first: &CoreConv, second: &CoreConv, x: &Tensor<4>) -> Option<Tensor<4>> {
    let [n, _, h, w] = x.dims();
    let (a, b) = (first.packed(), second.packed());
    if !on_core(x) || first.has_prologue() || second.has_prologue() || !a.pairs_with(b, h, w) {
        return None;
    }
    let (out, oh, ow) =
        with_host_values(x, |v| a.forward_pair(b, v, n, (h, w)))?.expect(PACKED_FITS);
    Some(Tensor::from_data(
        TensorData::new(out, [n, b.c_out(), oh, ow]),
        &x.device(),
    ))
}

/// A dense block, the input and every layer's new channels concatenated, with each layer
/// `[conv1, conv2]` (its norms folded in): the output's channels are allocated once and each
/// layer writes its new channels in place after the ones it read, so the growing concatenation
/// is never copied.
pub fn dense_block(layers: &[Option<[&CoreConv; 2]>], x: &Tensor<4>) -> Option<Tensor<4>> {
    if !on_core(x) {
        return None;
    }
    let layers: Vec<[&CoreConv; 2]> = layers.iter().copied().collect::<Option<_>>()?;
    let [n, c, h, w] = x.dims();
    let hw = h * w;
    let total = c + layers.iter().map(|[_, c2]| c2.c_out()).sum::<usize>();
    let mid_channels = layers.iter().map(|[c1, _]| c1.c_out()).max().unwrap_or(0);
    let mut out = crate::cpu::zeroed(n * total * hw);
    with_host_values(x, |v| {
        for (dst, src) in out.chunks_exact_mut(total * hw).zip(v.chunks_exact(c * hw)) {
            copy_over_threads(&mut dst[..c * hw], src);
        }
    })?;
    let mut mid = crate::cpu::zeroed(mid_channels * hw);
    for image in out.chunks_exact_mut(total * hw) {
        let mut seen = c;
        for [c1, c2] in &layers {
            let (features, rest) = image.split_at_mut(seen * hw);
            let mid = &mut mid[..c1.c_out() * hw];
            c1.forward_image(features, h, w, mid).expect(PACKED_FITS);
            c2.forward_image(mid, h, w, &mut rest[..c2.c_out() * hw])
                .expect(PACKED_FITS);
            seen += c2.c_out();
        }
    }
    Some(Tensor::from_data(
        TensorData::new(out, [n, total, h, w]),
        &x.device(),
    ))
}

/// What the Detect decode needs of its head: anchors per level, values per anchor, the
/// levels' strides and anchors.
#[derive(Clone, Debug)]
pub struct DetectLayout<'a> {
    /// Anchors per level.
    pub anchors_per_level: usize,
    /// Values per anchor: `(cx, cy, w, h, obj)` and the classes.
    pub outputs: usize,
    /// Each level's stride in input pixels.
    pub strides: &'a [usize],
    /// The anchors, `[level, anchor, (w, h)]` in stride units.
    pub anchors: Tensor<3>,
}

/// YOLOv5's Detect decode of the raw maps into `[B, rows, outputs]` rows of `(cx, cy, w, h, obj,
/// classes...)` in input pixels, in one pass over the host buffers with the burn form's
/// arithmetic in its order (so the same values, bit for bit): burn's permute, slices and
/// concatenations copy the maps about seven times. `None` where a map does not have the
/// layout's shape.
pub fn detect_decode(raw: &[Tensor<4>], layout: DetectLayout) -> Option<Tensor<3>> {
    use rayon::prelude::*;
    /// Pixels a task decodes: its `no` rows of the transposed output stay in the L1 cache.
    const BLOCK: usize = 64;
    let (no, na) = (layout.outputs, layout.anchors_per_level);
    let b = raw.first()?.dims()[0];
    if raw.len() != layout.strides.len()
        || layout.anchors.dims() != [raw.len(), na, 2]
        || !raw.iter().all(on_core)
    {
        return None;
    }
    let anchors = crate::cpu::host_values(layout.anchors)?;
    let mut rows = 0;
    for x in raw {
        let [bx, c, ny, nx] = x.dims();
        if bx != b || c != na * no {
            return None;
        }
        rows += na * ny * nx;
    }
    // Not zeroed: every value is written below, and a zeroing pass is a whole extra write.
    let mut out = Vec::<f32>::with_capacity(b * rows * no);
    let dst = &mut out.spare_capacity_mut()[..b * rows * no];
    let mut first = 0;
    for (level, x) in raw.iter().enumerate() {
        let [_, _, ny, nx] = x.dims();
        let hw = ny * nx;
        let stride = layout.strides[level] as f32;
        with_host_values(x, |v| {
            // Per image and anchor, `hw` rows of `no` values, in blocks of pixels.
            let regions = dst
                .chunks_exact_mut(rows * no)
                .flat_map(|image| image[first * no..][..na * hw * no].chunks_exact_mut(hw * no))
                .enumerate();
            let blocks = regions.flat_map(|(i, region)| {
                region
                    .chunks_mut(BLOCK * no)
                    .enumerate()
                    .map(move |(j, block)| (i, j * BLOCK, block))
            });
            let blocks: Vec<_> = blocks.collect();
            blocks.into_par_iter().for_each(|(i, p0, block)| {
                let (image, a) = (i / na, i % na);
                let maps = &v[(image * na + a) * no * hw..][..no * hw];
                let anchor = &anchors[(level * na + a) * 2..][..2];
                let len = block.len() / no;
                let mut s = [0f32; BLOCK];
                for j in 0..no {
                    let s = &mut s[..len];
                    s.copy_from_slice(&maps[j * hw + p0..][..len]);
                    sigmoid_in_place(s);
                    for (q, &s) in s.iter().enumerate() {
                        let p = p0 + q;
                        // As the burn form: `(2 s + grid) * stride`, the grid holding the
                        // -0.5; `(2 s)^2 * (anchor * stride)`.
                        block[q * no + j].write(match j {
                            0 => (s * 2.0 + ((p % nx) as f32 - 0.5)) * stride,
                            1 => (s * 2.0 + ((p / nx) as f32 - 0.5)) * stride,
                            2 | 3 => (s * 2.0) * (s * 2.0) * (anchor[j - 2] * stride),
                            _ => s,
                        });
                    }
                }
            });
        })?;
        first += na * hw;
    }
    // SAFETY: the levels' regions tile each image's rows, and every block of a region had its
    // `no` values written for each of its pixels.
    unsafe { out.set_len(b * rows * no) };
    Some(Tensor::from_data(
        TensorData::new(out, [b, rows, no]),
        &raw[0].device(),
    ))
}
