//! Where a training window lies in a frame, and where a vessel's box goes when its frame turns.

use crate::rng::Rng;

/// A box `[x1, y1, x2, y2]` of a `size` frame after `image`'s clockwise rotation by `k`
/// quarter turns.
pub(super) fn rotate_box([x1, y1, x2, y2]: [f32; 4], k: usize, (w, h): (f32, f32)) -> [f32; 4] {
    match k % 4 {
        1 => [h - y2, x1, h - y1, x2],
        2 => [w - x2, h - y2, w - x1, h - y1],
        3 => [y1, w - x2, y2, w - x1],
        _ => [x1, y1, x2, y2],
    }
}

/// The first pixel of a random `window` of a `frame` along one axis: uniform over the frame, or,
/// given a span `(lo, hi)`, uniform over the starts whose window holds the span (its centre, if
/// the span is wider than the window). One draw either way, so a run's stream is the same.
pub(super) fn window_start(
    rng: &mut Rng,
    frame: usize,
    window: usize,
    span: Option<(f32, f32)>,
) -> usize {
    let last = frame - window;
    let (first, last) = match span {
        Some((lo, hi)) => {
            let (lo, hi) = if hi - lo > window as f32 {
                let c = 0.5 * (lo + hi);
                (c, c)
            } else {
                (lo, hi)
            };
            let first = (hi - window as f32).ceil().clamp(0.0, last as f32) as usize;
            (
                first,
                (lo.floor().clamp(0.0, last as f32) as usize).max(first),
            )
        }
        None => (0, last),
    };
    first + rng.below(last - first + 1)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::Rng;

    #[test]
    fn a_box_turns_with_its_frame() {
        // A 40x30 frame: turning it by a quarter four times brings a box back; each turn keeps
        // it inside the turned frame's bounds.
        let b = [2.0, 5.0, 12.0, 9.0];
        let mut turned = b;
        let mut size = (40.0, 30.0);
        for _ in 0..4 {
            turned = rotate_box(turned, 1, size);
            size = (size.1, size.0);
            assert!(
                turned[0] >= 0.0 && turned[2] <= size.0 && turned[1] >= 0.0 && turned[3] <= size.1
            );
        }
        assert_eq!(turned, b);
        // Clockwise: the top-left corner goes to the top-right.
        assert_eq!(
            rotate_box([0.0, 0.0, 1.0, 1.0], 1, (40.0, 30.0)),
            [29.0, 0.0, 30.0, 1.0]
        );
        assert_eq!(rotate_box(b, 2, (40.0, 30.0)), [28.0, 21.0, 38.0, 25.0]);
        assert_eq!(rotate_box(b, 3, (40.0, 30.0)), [5.0, 28.0, 9.0, 38.0]);
    }

    #[test]
    fn a_vessel_window_always_holds_the_vessel() {
        let mut rng = Rng::new(3);
        for _ in 0..500 {
            let x0 = window_start(&mut rng, 640, 256, Some((500.0, 530.0)));
            assert!(x0 as f32 <= 500.0 && x0 as f32 + 256.0 >= 530.0, "{x0}");
            // Wider than the window: its centre is held.
            let x0 = window_start(&mut rng, 640, 256, Some((10.0, 600.0)));
            assert!(x0 as f32 <= 305.0 && x0 as f32 + 256.0 >= 305.0, "{x0}");
            // At the frame's edge the window stays inside the frame.
            let x0 = window_start(&mut rng, 640, 256, Some((630.0, 640.0)));
            assert_eq!(x0, 384);
        }
        // Without a span: every start is drawn, as a uniform crop draws it.
        let (mut a, mut b) = (Rng::new(9), Rng::new(9));
        let starts: std::collections::BTreeSet<_> = (0..2000)
            .map(|_| window_start(&mut a, 40, 32, None))
            .collect();
        assert_eq!(starts, (0..=8).collect());
        for _ in 0..2000 {
            b.below(9);
        }
        assert_eq!(a.next_u64(), b.next_u64());
    }
}
