//! ultralytics' `non_max_suppression` on the decoded predictions, on the host.

/// NMS settings; the default is detect.py's.
#[derive(Debug, Clone, PartialEq)]
pub struct NmsConfig {
    /// Objectness threshold, and then `obj * cls` threshold.
    pub conf_threshold: f32,
    /// Boxes overlapping a better one by more than this IoU are dropped.
    pub iou_threshold: f32,
    /// Most detections kept per image.
    pub max_det: usize,
    /// Most candidates passed into NMS (the best by confidence).
    pub max_nms: usize,
    /// Suppress across classes instead of per class.
    pub agnostic: bool,
    /// Keep only these class ids (all when `None`).
    pub classes: Option<Vec<usize>>,
}

impl Default for NmsConfig {
    fn default() -> Self {
        NmsConfig {
            conf_threshold: 0.25,
            iou_threshold: 0.45,
            max_det: 1000,
            max_nms: 30_000,
            agnostic: false,
            classes: None,
        }
    }
}

/// A box that survived NMS, in network-input pixels.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RawDetection {
    /// `[x1, y1, x2, y2]`.
    pub bbox: [f32; 4],
    /// `objectness * class probability`.
    pub confidence: f32,
    /// Best class.
    pub class_id: usize,
}

/// ultralytics' class offset, which keeps per-class NMS in one pass.
const MAX_WH: f32 = 7680.0;

fn iou(a: &[f32; 4], b: &[f32; 4]) -> f32 {
    let area = |r: &[f32; 4]| (r[2] - r[0]) * (r[3] - r[1]);
    let w = (a[2].min(b[2]) - a[0].max(b[0])).max(0.0);
    let h = (a[3].min(b[3]) - a[1].max(b[1])).max(0.0);
    let inter = w * h;
    inter / (area(a) + area(b) - inter)
}

/// Runs NMS over `rows` of `(cx, cy, w, h, obj, cls...)` with `no` values each, best
/// confidence first. Rows with NaN scores never pass the thresholds.
pub fn non_max_suppression(rows: &[f32], no: usize, cfg: &NmsConfig) -> Vec<RawDetection> {
    if no < 6 {
        return Vec::new();
    }
    let mut candidates: Vec<RawDetection> = rows
        .chunks_exact(no)
        .filter(|r| r[4] > cfg.conf_threshold)
        .filter_map(|r| {
            let obj = r[4];
            // First maximum, as torch.max: a NaN score never wins a `>` comparison.
            let mut best = (0, r[5] * obj);
            for (k, &c) in r[5..].iter().enumerate().skip(1) {
                let v = c * obj;
                if v > best.1 || best.1.is_nan() {
                    best = (k, v);
                }
            }
            let (class_id, confidence) = best;
            // Written so that a NaN confidence fails too.
            let passes = confidence > cfg.conf_threshold;
            let wanted = cfg
                .classes
                .as_ref()
                .is_none_or(|keep| keep.contains(&class_id));
            if !passes || !wanted {
                return None;
            }
            let (cx, cy, w, h) = (r[0], r[1], r[2], r[3]);
            let bbox = [cx - w / 2.0, cy - h / 2.0, cx + w / 2.0, cy + h / 2.0];
            bbox.iter().all(|v| v.is_finite()).then_some(RawDetection {
                bbox,
                confidence,
                class_id,
            })
        })
        .collect();
    candidates.sort_by(|a, b| b.confidence.total_cmp(&a.confidence));
    candidates.truncate(cfg.max_nms);

    let offset = |d: &RawDetection| {
        let c = if cfg.agnostic {
            0.0
        } else {
            d.class_id as f32 * MAX_WH
        };
        [d.bbox[0] + c, d.bbox[1] + c, d.bbox[2] + c, d.bbox[3] + c]
    };
    let shifted: Vec<[f32; 4]> = candidates.iter().map(offset).collect();
    let mut suppressed = vec![false; candidates.len()];
    let mut kept = Vec::new();
    for i in 0..candidates.len() {
        // `max_det` of 0 keeps nothing, as torchvision's slice does (found by fuzzing).
        if kept.len() >= cfg.max_det {
            break;
        }
        if suppressed[i] {
            continue;
        }
        kept.push(candidates[i]);
        for j in i + 1..candidates.len() {
            if !suppressed[j] && iou(&shifted[i], &shifted[j]) > cfg.iou_threshold {
                suppressed[j] = true;
            }
        }
    }
    kept
}

#[cfg(test)]
mod tests {
    use super::*;

    fn row(cx: f32, cy: f32, w: f32, h: f32, obj: f32, cls: &[f32]) -> Vec<f32> {
        let mut r = vec![cx, cy, w, h, obj];
        r.extend_from_slice(cls);
        r
    }

    #[test]
    fn overlapping_boxes_of_one_class_merge_other_classes_stay() {
        let rows: Vec<f32> = [
            row(50.0, 50.0, 20.0, 20.0, 0.9, &[0.9, 0.1]),
            row(52.0, 50.0, 20.0, 20.0, 0.8, &[0.9, 0.1]),
            row(52.0, 50.0, 20.0, 20.0, 0.8, &[0.1, 0.95]),
            row(200.0, 50.0, 20.0, 20.0, 0.2, &[1.0, 0.0]),
        ]
        .concat();
        let d = non_max_suppression(&rows, 7, &NmsConfig::default());
        assert_eq!(d.len(), 2, "{d:?}");
        assert_eq!(d[0].class_id, 0);
        assert!((d[0].confidence - 0.81).abs() < 1e-6);
        assert_eq!(d[0].bbox, [40.0, 40.0, 60.0, 60.0]);
        assert_eq!(d[1].class_id, 1);
        let agnostic = NmsConfig {
            agnostic: true,
            ..NmsConfig::default()
        };
        assert_eq!(non_max_suppression(&rows, 7, &agnostic).len(), 1);
    }

    #[test]
    fn nan_and_infinite_rows_are_dropped() {
        let rows: Vec<f32> = [
            row(f32::NAN, 5.0, 2.0, 2.0, 0.9, &[0.9]),
            row(5.0, 5.0, f32::INFINITY, 2.0, 0.9, &[0.9]),
            row(5.0, 5.0, 2.0, 2.0, f32::NAN, &[0.9]),
            row(5.0, 5.0, 2.0, 2.0, 0.9, &[f32::NAN]),
        ]
        .concat();
        assert!(non_max_suppression(&rows, 6, &NmsConfig::default()).is_empty());
    }
}
