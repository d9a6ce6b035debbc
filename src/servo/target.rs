//! Which box is the target: the class filter first, then, while a track is held, only a box
//! that continues it (a detector's best box can jump to another vessel, or to a false box), and
//! confidence only to start a track.

use crate::yolo::Detection;

/// Selection rules.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct TargetSelector {
    /// Class ids accepted as the target (COCO `boat` is 8); empty accepts every class.
    pub classes: Vec<usize>,
    /// Boxes below this confidence are ignored.
    pub min_confidence: f32,
    /// A box continues the track when its IoU with the last one reaches this...
    pub continuity_iou: f32,
    /// ...or its centre lies within this fraction of the frame width of the last centre...
    pub continuity_distance: f32,
    /// ...and its height is within this factor of the last one's (a nearer or farther vessel
    /// crossing the track has another size).
    pub max_height_ratio: f32,
}

impl Default for TargetSelector {
    fn default() -> Self {
        TargetSelector {
            classes: vec![8],
            min_confidence: 0.25,
            continuity_iou: 0.1,
            continuity_distance: 0.15,
            max_height_ratio: 1.5,
        }
    }
}

/// Intersection over union of two `[x1, y1, x2, y2]` boxes; 0 for empty or invalid ones.
pub fn iou(a: [f32; 4], b: [f32; 4]) -> f32 {
    let area = |r: [f32; 4]| (r[2] - r[0]).max(0.0) * (r[3] - r[1]).max(0.0);
    let inter = area([
        a[0].max(b[0]),
        a[1].max(b[1]),
        a[2].min(b[2]),
        a[3].min(b[3]),
    ]);
    let union = area(a) + area(b) - inter;
    if union > 0.0 && union.is_finite() {
        inter / union
    } else {
        0.0
    }
}

/// A box with finite, ordered corners (others are ignored, whatever the detector said).
pub fn is_valid_box(b: [f32; 4]) -> bool {
    b.iter().all(|v| v.is_finite()) && b[2] > b[0] && b[3] > b[1]
}

impl TargetSelector {
    /// The target among `detections` in a frame `width` pixels wide, given the box followed
    /// so far (where it is expected now): with one, only a box that continues it, or none.
    pub fn select<'a>(
        &self,
        detections: &'a [Detection],
        last: Option<[f32; 4]>,
        width: f32,
    ) -> Option<&'a Detection> {
        let candidates = detections.iter().filter(|d| {
            (self.classes.is_empty() || self.classes.contains(&d.class_id))
                && d.confidence.is_finite()
                && d.confidence >= self.min_confidence
                && is_valid_box(d.bbox)
        });
        let best = |a: &&Detection, b: &&Detection| a.confidence.total_cmp(&b.confidence);
        let Some(last) = last.filter(|b| is_valid_box(*b)) else {
            return candidates.max_by(best);
        };
        let centre = |b: [f32; 4]| ((b[0] + b[2]) / 2.0, (b[1] + b[3]) / 2.0);
        let (lx, ly) = centre(last);
        let distance = |d: &Detection| {
            let (x, y) = centre(d.bbox);
            (x - lx).hypot(y - ly)
        };
        let height = |b: [f32; 4]| b[3] - b[1];
        let ratio = |d: &Detection| {
            let (a, b) = (height(d.bbox), height(last));
            a.max(b) / a.min(b)
        };
        candidates
            .filter(|d| {
                (iou(d.bbox, last) >= self.continuity_iou
                    || distance(d) <= self.continuity_distance * width)
                    && ratio(d) <= self.max_height_ratio
            })
            .max_by(|a, b| {
                iou(a.bbox, last)
                    .total_cmp(&iou(b.bbox, last))
                    .then(distance(b).total_cmp(&distance(a)))
            })
    }
}
