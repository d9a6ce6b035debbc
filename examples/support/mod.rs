//! What the examples share beyond the library: how a tool ends (`exit_with`), progress bars,
//! output paths, the set-up step they run on their own, a `WxH` parser, and the servo and
//! report of a closed-loop run (`servo_sim`, `servo_sweep`).
#![allow(dead_code)] // each example uses its own part

use std::path::{Path, PathBuf};
use std::process::{Command, ExitCode, Stdio};

use indicatif::{ProgressBar, ProgressStyle};

use usv_vision::dehaze::DehazeMethod;
use usv_vision::haze::Weather;
use usv_vision::pipeline::StageTimes;
use usv_vision::servo::{Servo, ServoConfig};
use usv_vision::sim::{PinholeCamera, ScenarioConfig, SimOutcome};
use usv_vision::yolo::Detector;
use usv_vision::{Error, Result};

/// Ends a command-line tool: success, or the error on stderr after the tool's name, exit 1.
pub fn exit_with(tool: &str, result: Result<()>) -> ExitCode {
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("{tool}: {e}");
            ExitCode::FAILURE
        }
    }
}

/// A bar over `n` files, hidden for a single file (nothing to watch).
pub fn files_bar(n: usize) -> ProgressBar {
    if n <= 1 {
        return ProgressBar::hidden();
    }
    ProgressBar::new(n as u64).with_style(
        ProgressStyle::with_template("{bar:30} {pos}/{len} {per_sec} eta {eta} {msg}")
            .expect("valid template"),
    )
}

/// A bar over simulated seconds, with the run's state in its message.
pub fn sim_bar(max_s: f32) -> ProgressBar {
    ProgressBar::new(max_s.ceil().max(1.0) as u64).with_style(
        ProgressStyle::with_template("{bar:30} {pos}/{len} sim s, {elapsed} elapsed {msg}")
            .expect("valid template"),
    )
}

/// `DIR/<stem><suffix>` for each input, refusing inputs whose stems collide (one output would
/// silently overwrite another).
pub fn output_paths(dir: &Path, inputs: &[PathBuf], suffix: &str) -> Result<Vec<PathBuf>> {
    let mut seen = std::collections::HashMap::new();
    inputs
        .iter()
        .map(|input| {
            let stem = input
                .file_stem()
                .map(|s| s.to_string_lossy().into_owned())
                .filter(|s| !s.is_empty())
                .ok_or_else(|| {
                    Error::InvalidInput(format!("{} has no file name", input.display()))
                })?;
            if let Some(first) = seen.insert(stem.clone(), input) {
                return Err(Error::InvalidInput(format!(
                    "{} and {} would both write {}",
                    first.display(),
                    input.display(),
                    dir.join(format!("{stem}{suffix}")).display()
                )));
            }
            Ok(dir.join(format!("{stem}{suffix}")))
        })
        .collect()
}

/// Where the README's set-up puts YOLOv5s, relative to the repository root.
pub const YOLOV5S: &str = "weights/yolov5s.safetensors";

/// Makes sure YOLOv5 weights are at `path` before a model is loaded. Where `path` is the
/// default file and it is missing, `tools/fetch_yolov5s.sh` fetches and converts it (the same
/// pinned, sha256-checked source as the README's set-up, with its progress on the terminal), so
/// that one command runs the main job on a fresh clone; later runs find it and fetch nothing.
/// Any other missing path is the caller's mistake, said as such.
pub fn ensure_yolov5s(tool: &str, path: &Path) -> Result<()> {
    if path.exists() {
        return Ok(());
    }
    let repo = Path::new(env!("CARGO_MANIFEST_DIR"));
    if path != Path::new(YOLOV5S) && path != repo.join(YOLOV5S) {
        return Err(Error::InvalidInput(format!(
            "{} does not exist: give a converted YOLOv5 checkpoint (tools/convert_yolov5.py), \
             or leave the option out to use {YOLOV5S}, fetched on first use",
            path.display()
        )));
    }
    let script = repo.join("tools/fetch_yolov5s.sh");
    let setup = |reason: String| Error::Setup {
        what: path.display().to_string(),
        reason,
    };
    if !script.exists() {
        return Err(setup(format!(
            "{} is not there (was the checkout moved after the build?): rebuild from the \
             checkout, or put a converted yolov5s.safetensors at {}",
            script.display(),
            path.display()
        )));
    }
    eprintln!(
        "{tool}: {} is missing: fetching and converting YOLOv5s once (tools/fetch_yolov5s.sh)",
        path.display()
    );
    let status = Command::new("bash")
        .arg(&script)
        .arg(path)
        .stdin(Stdio::null())
        // Its progress goes with this tool's messages, leaving stdout to the tool's results.
        .stdout(std::io::stderr())
        .status()
        .map_err(|e| setup(format!("could not run bash for {}: {e}", script.display())))?;
    if !status.success() {
        let how = match status.code() {
            Some(code) => format!("exited with code {code}"),
            None => "was stopped by a signal".into(),
        };
        return Err(setup(format!(
            "tools/fetch_yolov5s.sh {how} (its message is above); fix that and run the \
             command again, or run `bash tools/fetch_yolov5s.sh` by hand"
        )));
    }
    if !path.exists() {
        return Err(setup(format!(
            "tools/fetch_yolov5s.sh succeeded but wrote no {}",
            path.display()
        )));
    }
    Ok(())
}

/// A `WxH` size given to `flag`.
pub fn parse_size(flag: &str, s: &str) -> Result<(u32, u32)> {
    let bad = || Error::InvalidInput(format!("{flag} `{s}` is not WxH"));
    let (w, h) = s.split_once(['x', 'X']).ok_or_else(bad)?;
    Ok((w.parse().map_err(|_| bad())?, h.parse().map_err(|_| bad())?))
}

/// The generator the closed loop uses for `weather` unless told otherwise.
pub fn default_generator(weather: Weather) -> PathBuf {
    PathBuf::from(match weather {
        Weather::Sand => "weights/dehaze-sand.safetensors",
        _ => "weights/dehaze-fog.safetensors",
    })
}

/// A fresh servo for `camera`, steering on `detector`'s `boat` class: one per closed-loop run
/// (the detector and dehazer may serve many).
pub fn servo_for(camera: &PinholeCamera, detector: &Detector) -> Result<Servo> {
    let mut config = ServoConfig {
        focal_px: camera.focal_px(),
        ..ServoConfig::default()
    };
    if let Some(boat) = detector.class_id("boat") {
        config.selector.classes = vec![boat];
    }
    Servo::new(config)
}

/// What a closed-loop run reports (`servo_sim --json`, one file per run of `servo_sweep`):
/// the keys other tools read, plus the scenario that made it.
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub struct Report {
    pub reached: bool,
    pub time_s: f32,
    pub final_distance_m: f32,
    pub min_distance_m: f32,
    pub detected_fraction: f32,
    pub collision: bool,
    pub lost_events: usize,
    /// The servo steered on the distractor in some frame (false in runs made before there
    /// was one).
    #[serde(default)]
    pub wrong_target: bool,
    /// Smallest clearance between the USV's hull and any other, edge to edge, metres (absent
    /// from runs made before it was measured).
    #[serde(default)]
    pub min_clearance_m: Option<f32>,
    pub weather: String,
    pub visibility_m: f32,
    pub dehaze: String,
    pub start_range_m: f32,
    pub seed: u64,
    pub frames: usize,
    /// Frames found stale (a frozen camera) and not processed.
    #[serde(default)]
    pub stale_frames: usize,
    /// Frames skipped while the one before was still being perceived.
    #[serde(default)]
    pub skipped_frames: usize,
    pub mean_stage_ms: StageTimes,
    /// The faults applied (absent from runs made before they existed: none).
    #[serde(default)]
    pub faults: usv_vision::sim::Faults,
    /// Half-width of the mission's window around the target's bearing, degrees (absent: no
    /// cue, or a run made before there was one).
    #[serde(default)]
    pub cue_deg: Option<f32>,
    /// What the convolutions multiplied in (`f32`, `bf16`; absent from runs made before the
    /// choice existed: f32).
    #[serde(default = "f32_name")]
    pub precision: String,
}

fn f32_name() -> String {
    "f32".into()
}

impl Report {
    /// The report of `outcome`, a run of `config` dehazed by `method`.
    pub fn new(outcome: &SimOutcome, config: &ScenarioConfig, method: DehazeMethod) -> Self {
        Report {
            reached: outcome.reached,
            time_s: outcome.time_s,
            final_distance_m: outcome.final_distance_m,
            min_distance_m: outcome.min_distance_m,
            detected_fraction: outcome.detected_fraction,
            collision: outcome.collision,
            lost_events: outcome.lost_events,
            wrong_target: outcome.wrong_target,
            min_clearance_m: Some(outcome.min_clearance_m),
            weather: config.weather.name().into(),
            visibility_m: config.visibility_m,
            dehaze: method.name().into(),
            start_range_m: config.start_range_m,
            seed: config.seed,
            frames: outcome.frames,
            stale_frames: outcome.stale_frames,
            skipped_frames: outcome.skipped_frames,
            mean_stage_ms: outcome.mean_times,
            faults: config.faults,
            cue_deg: config.cue.map(|c| c.tolerance_deg),
            precision: f32_name(),
        }
    }

    /// The one line `servo_sim` prints.
    pub fn line(&self) -> String {
        format!(
            "weather={} visibility_m={} dehaze={} start_range_m={:.0} seed={} reached={} time_s={:.1} final_distance_m={:.1} min_distance_m={:.1} detected_fraction={:.2} collision={} lost_events={} wrong_target={}",
            self.weather,
            self.visibility_m,
            self.dehaze,
            self.start_range_m,
            self.seed,
            self.reached,
            self.time_s,
            self.final_distance_m,
            self.min_distance_m,
            self.detected_fraction,
            self.collision,
            self.lost_events,
            self.wrong_target
        )
    }
}
