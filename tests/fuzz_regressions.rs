//! Replays every input under tests/fixtures/fuzz/<target>/ through the cargo-fuzz targets'
//! entry points (`usv_vision::fuzz`): the starting corpora from `tools/make_fuzz_seeds.py` and
//! every input a fuzzing run found a bug with, so each stays fixed.

mod common;

use std::panic::{AssertUnwindSafe, catch_unwind};

use common::fixture;

fn replay(target: &str, run: fn(&[u8])) {
    let dir = fixture(&format!("fuzz/{target}"));
    let mut files: Vec<_> = std::fs::read_dir(&dir)
        .unwrap_or_else(|e| panic!("{}: {e}", dir.display()))
        .map(|e| e.unwrap().path())
        .collect();
    files.sort();
    assert!(!files.is_empty(), "no inputs in {}", dir.display());
    let failed: Vec<String> = files
        .iter()
        .filter(|f| {
            let data = std::fs::read(f).unwrap();
            catch_unwind(AssertUnwindSafe(|| run(&data))).is_err()
        })
        .map(|f| f.display().to_string())
        .collect();
    assert!(
        failed.is_empty(),
        "{target}: these inputs break a promise: {failed:?}"
    );
}

#[test]
fn weights_inputs() {
    replay("weights", usv_vision::fuzz::weights);
}

#[test]
fn letterbox_inputs() {
    replay("letterbox", usv_vision::fuzz::letterbox);
}

#[test]
fn nms_inputs() {
    replay("nms", usv_vision::fuzz::nms);
}

#[test]
fn servo_inputs() {
    replay("servo", usv_vision::fuzz::servo);
}
