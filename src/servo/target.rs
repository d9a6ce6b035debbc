//! Which box is the target: the class filter first, then what is known of where it should be
//! (a detector's best box can jump to another vessel, or to a false box): while a track is
//! held, only a box that continues it; with only a bearing (a mission's cue, a track gone
//! cold), only a box near that bearing; and confidence only among what is left.

use crate::detection::Detection;

/// Selection rules.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct TargetSelector {
    /// Class ids accepted as the target (COCO `boat` is 8); empty accepts every class.
    pub classes: Vec<usize>,
    /// Boxes below this confidence are ignored.
    pub min_confidence: f32,
    /// A box continues the track when its IoU with the expected one reaches this...
    pub continuity_iou: f32,
    /// ...or its centre lies within this fraction of the frame width of the expected centre...
    pub continuity_distance: f32,
    /// ...and its height is within this factor of the expected one's (a nearer or farther
    /// vessel crossing the track has another size)...
    pub max_height_ratio: f32,
    /// ...and its width within this factor (one box round two vessels, where one passes in
    /// front of the other, is as high as the target but much wider).
    #[serde(default = "default_max_width_ratio")]
    pub max_width_ratio: f32,
    /// A box of any class continues the track when its IoU with the expected box reaches
    /// this (YOLOv5 calls a dhow whose sail fills the frame an airplane); `None`: only
    /// [`TargetSelector::classes`] ever do.
    #[serde(default = "default_any_class_iou")]
    pub any_class_iou: Option<f32>,
}

fn default_any_class_iou() -> Option<f32> {
    Some(0.5)
}

fn default_max_width_ratio() -> f32 {
    1.6
}

impl Default for TargetSelector {
    fn default() -> Self {
        TargetSelector {
            classes: vec![8],
            min_confidence: 0.25,
            continuity_iou: 0.1,
            continuity_distance: 0.15,
            max_height_ratio: 1.3,
            max_width_ratio: default_max_width_ratio(),
            any_class_iou: default_any_class_iou(),
        }
    }
}

/// What is known of where the target is in this frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Expected {
    /// Nothing: the most confident box of a target class.
    Anywhere,
    /// Its bearing only: the most confident box whose centre column lies within
    /// `half_width_px` of `column_px`.
    Column {
        /// Pixel column of the expected bearing.
        column_px: f32,
        /// Half-width of the window, pixels.
        half_width_px: f32,
    },
    /// Its box, `[x1, y1, x2, y2]`: only a box that continues it.
    Box([f32; 4]),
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
    /// The target among `detections` in a frame `width` pixels wide, given what is
    /// `expected` of it; `None` when no box fits.
    pub fn select<'a>(
        &self,
        detections: &'a [Detection],
        expected: Expected,
        width: f32,
    ) -> Option<&'a Detection> {
        let usable = detections
            .iter()
            .filter(|d| d.confidence.is_finite() && d.confidence >= self.min_confidence)
            .filter(|d| is_valid_box(d.bbox));
        let of_class =
            |d: &Detection| self.classes.is_empty() || self.classes.contains(&d.class_id);
        let best = |a: &&Detection, b: &&Detection| a.confidence.total_cmp(&b.confidence);
        let centre = |b: [f32; 4]| ((b[0] + b[2]) / 2.0, (b[1] + b[3]) / 2.0);
        let last = match expected {
            Expected::Box(b) if is_valid_box(b) => b,
            Expected::Column {
                column_px,
                half_width_px,
            } if column_px.is_finite() && half_width_px.is_finite() => {
                return usable
                    .filter(|d| {
                        of_class(d) && (centre(d.bbox).0 - column_px).abs() <= half_width_px
                    })
                    .max_by(best);
            }
            _ => return usable.filter(|d| of_class(d)).max_by(best),
        };
        let (lx, ly) = centre(last);
        let distance = |d: &Detection| {
            let (x, y) = centre(d.bbox);
            (x - lx).hypot(y - ly)
        };
        let ratio = |d: &Detection, axis: usize| {
            let extent = |b: [f32; 4]| b[axis + 2] - b[axis];
            let (a, b) = (extent(d.bbox), extent(last));
            a.max(b) / a.min(b)
        };
        let class_ok = |d: &Detection| {
            of_class(d) || self.any_class_iou.is_some_and(|t| iou(d.bbox, last) >= t)
        };
        usable
            .filter(|d| {
                class_ok(d)
                    && (iou(d.bbox, last) >= self.continuity_iou
                        || distance(d) <= self.continuity_distance * width)
                    && ratio(d, 1) <= self.max_height_ratio
                    && ratio(d, 0) <= self.max_width_ratio
            })
            .max_by(|a, b| {
                iou(a.bbox, last)
                    .total_cmp(&iou(b.bbox, last))
                    .then(distance(b).total_cmp(&distance(a)))
            })
    }
}
