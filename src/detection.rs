//! What a detector reports, in the terms the rest of the crate uses: the servo, the simulator's
//! faults, the annotated pictures and the training plots read boxes without depending on the
//! detector that made them ([`crate::yolo`] today).

use serde::{Deserialize, Serialize};

/// One detected object, in the pixels of the frame it was found in.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Detection {
    /// Class index.
    pub class_id: usize,
    /// Class name from the checkpoint.
    #[serde(rename = "class")]
    pub class_name: String,
    /// `objectness * class probability`.
    pub confidence: f32,
    /// `[x1, y1, x2, y2]`, clipped to the image.
    #[serde(rename = "box")]
    pub bbox: [f32; 4],
}
