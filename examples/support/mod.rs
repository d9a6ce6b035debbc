//! What the examples share beyond the library: the set-up step they run on their own.

use std::path::Path;
use std::process::{Command, Stdio};

use usv_vision::{Error, Result};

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
