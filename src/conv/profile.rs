//! Where a forward pass spends its convolution time: wall time per layer shape and path,
//! recorded while [`start`] is in effect (`bench --layers`). Off, it costs one relaxed atomic
//! load per convolution.

use std::collections::BTreeMap;
use std::sync::Mutex;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Instant;

/// The path a convolution took.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord)]
pub enum Path {
    /// The direct convolution on f32 products (packed panels, or a 1x1 layer read in place).
    Direct,
    /// The direct convolution with output channels along the vector, input pixels broadcast
    /// (no packing: wide maps, strides 1 and 2, AVX-512).
    Broadcast,
    /// The direct convolution on bf16 pairs (AVX512_BF16).
    DirectBf16,
    /// The direct convolution on bf16 pairs read from channel-pair planes, unpacked (stride 1,
    /// AVX512_BF16).
    Planes,
    /// Winograd's F(4x4, 3x3).
    Winograd,
    /// The broadcast path's tile from or into channel-blocked images
    /// (`PackedConv::forward_layouts`).
    Blocked,
    /// The broadcast path a band of rows at a time, each band handed on at once: to the next
    /// layer (`PackedConv::forward_pair`: the record's time and multiply-adds both layers'),
    /// or to a consumer such as a pool (`PackedConv::forward_bands`: its time in the
    /// record's, its multiply-adds the convolution's alone).
    Banded,
}

/// One layer shape's record: every call of that shape and path, summed.
#[derive(Clone, Debug, PartialEq)]
pub struct LayerTime {
    /// Input channels.
    pub c_in: usize,
    /// Output channels.
    pub c_out: usize,
    /// Kernel height and width.
    pub kernel: [usize; 2],
    /// Stride (both axes).
    pub stride: usize,
    /// Input height and width.
    pub input: [usize; 2],
    /// The path the calls took.
    pub path: Path,
    /// Calls recorded.
    pub calls: usize,
    /// Their wall time in seconds, summed (each call's threads included), a call that ran
    /// beside other recorded calls (a block's bands on the pool's threads) charged its share
    /// of the time they ran together: the records sum to the time the calls took, not a
    /// multiple of it.
    pub seconds: f64,
    /// The direct convolution's multiply-adds of one call, times two.
    pub flop: f64,
}

type Key = (usize, usize, [usize; 2], usize, [usize; 2], Path);

static ON: AtomicBool = AtomicBool::new(false);
static TIMES: Mutex<BTreeMap<Key, (usize, f64, f64)>> = Mutex::new(BTreeMap::new());
static SHARES: Mutex<Shares> = Mutex::new(Shares {
    last: None,
    running: Vec::new(),
    next: 0,
});

/// The calls being timed and each one's share of the wall time so far: while `n` run at once,
/// each is charged `1 / n` of it.
struct Shares {
    /// When the shares were last brought up to date.
    last: Option<Instant>,
    /// Each running call's number and its seconds so far.
    running: Vec<(u64, f64)>,
    /// The next call's number.
    next: u64,
}

impl Shares {
    /// Charges the running calls their shares of the time since the last event, up to `now`.
    fn advance(&mut self, now: Instant) {
        if let Some(last) = self.last
            && !self.running.is_empty()
        {
            let share =
                now.saturating_duration_since(last).as_secs_f64() / self.running.len() as f64;
            for (_, seconds) in &mut self.running {
                *seconds += share;
            }
        }
        self.last = Some(now);
    }

    /// A call starting at `now`: its number.
    fn enter(&mut self, now: Instant) -> u64 {
        self.advance(now);
        let id = self.next;
        self.next += 1;
        self.running.push((id, 0.0));
        id
    }

    /// Call `id` ending at `now`: the seconds charged to it.
    fn leave(&mut self, id: u64, now: Instant) -> f64 {
        self.advance(now);
        match self.running.iter().position(|&(i, _)| i == id) {
            Some(at) => self.running.swap_remove(at).1,
            None => 0.0,
        }
    }
}

/// `m` locked, whatever a panic elsewhere left in it.
fn lock<T>(m: &Mutex<T>) -> std::sync::MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|e| e.into_inner())
}

/// Starts recording (clearing what an earlier recording left).
pub fn start() {
    lock(&TIMES).clear();
    ON.store(true, Ordering::Relaxed);
}

/// Stops recording and returns the records, the costliest first.
pub fn stop() -> Vec<LayerTime> {
    ON.store(false, Ordering::Relaxed);
    let times = std::mem::take(&mut *lock(&TIMES));
    let mut out: Vec<LayerTime> = times
        .into_iter()
        .map(
            |((c_in, c_out, kernel, stride, input, path), (calls, seconds, flop))| LayerTime {
                c_in,
                c_out,
                kernel,
                stride,
                input,
                path,
                calls,
                seconds,
                flop,
            },
        )
        .collect();
    out.sort_by(|a, b| b.seconds.total_cmp(&a.seconds));
    out
}

/// Runs `f`, the call of one convolution described by `layer` (its `calls`, `seconds` and
/// `flop` fields unused), timing it while recording is on.
pub(super) fn timed<R>(layer: impl FnOnce() -> LayerTime, f: impl FnOnce() -> R) -> R {
    if !ON.load(Ordering::Relaxed) {
        return f();
    }
    let id = lock(&SHARES).enter(Instant::now());
    let r = f();
    let seconds = lock(&SHARES).leave(id, Instant::now());
    let l = layer();
    let key = (l.c_in, l.c_out, l.kernel, l.stride, l.input, l.path);
    let mut times = lock(&TIMES);
    let entry = times.entry(key).or_insert((0, 0.0, l.flop));
    entry.0 += 1;
    entry.1 += seconds;
    r
}

#[cfg(test)]
mod tests {
    use std::time::Duration;

    use super::*;
    use crate::conv::{Activation, Isa, PackedConv};

    /// Two calls overlapping for 2 of their 4 and 3 ms, a third alone after them: each is
    /// charged half of the overlap, and the charges sum to the 6 ms that passed.
    #[test]
    fn calls_running_together_share_the_time_they_overlap() {
        let t0 = Instant::now();
        let at = |ms: u64| t0 + Duration::from_millis(ms);
        let mut shares = Shares {
            last: None,
            running: Vec::new(),
            next: 0,
        };
        let a = shares.enter(at(0));
        let b = shares.enter(at(2));
        let charged_a = shares.leave(a, at(4));
        let charged_b = shares.leave(b, at(5));
        let c = shares.enter(at(5));
        let charged_c = shares.leave(c, at(6));
        let close = |got: f64, want_ms: f64| (got - want_ms * 1e-3).abs() < 1e-9;
        assert!(close(charged_a, 3.0), "{charged_a}");
        assert!(close(charged_b, 2.0), "{charged_b}");
        assert!(close(charged_c, 1.0), "{charged_c}");
        assert!(shares.running.is_empty());
        assert_eq!(shares.leave(a, at(7)), 0.0, "a call that already left");
    }

    #[test]
    fn recording_counts_each_call_of_a_shape_and_nothing_when_off() {
        // A shape no other test uses: records of concurrent tests stay apart.
        let (c_in, c_out, h, w) = (5, 7, 13, 11);
        let weight: Vec<f32> = (0..c_out * c_in * 9).map(|i| i as f32 * 1e-3).collect();
        let conv = PackedConv::new(
            &weight,
            [c_out, c_in, 3, 3],
            None,
            2,
            1,
            Activation::Identity,
            Isa::detect(),
        )
        .unwrap();
        let x = vec![0.5f32; c_in * h * w];
        let ours = |records: &[LayerTime]| {
            records
                .iter()
                .filter(|l| (l.c_in, l.c_out, l.input) == (c_in, c_out, [h, w]))
                .cloned()
                .collect::<Vec<_>>()
        };
        conv.forward(&x, 1, h, w).unwrap();
        start();
        conv.forward(&x, 1, h, w).unwrap();
        conv.forward(&x, 1, h, w).unwrap();
        let recorded = ours(&stop());
        conv.forward(&x, 1, h, w).unwrap();
        assert_eq!(recorded.len(), 1, "{recorded:?}");
        let l = &recorded[0];
        assert_eq!(
            (l.kernel, l.stride, l.path, l.calls),
            ([3, 3], 2, Path::Direct, 2)
        );
        assert!(l.seconds > 0.0);
        // 7 x (5 x 3 x 3) multiply-adds for each of the 7 x 6 output pixels.
        assert_eq!(l.flop, 2.0 * (7 * 45 * 7 * 6) as f64);
        start();
        assert!(ours(&stop()).is_empty(), "a call after stop was recorded");
    }
}
