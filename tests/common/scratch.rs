//! A scratch directory for one test, removed afterwards: shared by the integration tests
//! (`tests/common`) and the library's unit tests (`src/lib.rs` includes this file).

use std::path::{Path, PathBuf};

/// A fresh scratch directory for one test, removed when it goes out of scope, unless the test
/// is failing (then it stays, to be looked at): runs would otherwise leave hundreds of MB each.
pub fn scratch(name: &str) -> Scratch {
    let d = std::env::temp_dir().join(format!("usv-vision-test-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    Scratch(d)
}

/// A test's scratch directory ([`scratch`]).
pub struct Scratch(PathBuf);

impl std::ops::Deref for Scratch {
    type Target = Path;
    fn deref(&self) -> &Path {
        &self.0
    }
}

impl AsRef<Path> for Scratch {
    fn as_ref(&self) -> &Path {
        &self.0
    }
}

impl AsRef<std::ffi::OsStr> for Scratch {
    fn as_ref(&self) -> &std::ffi::OsStr {
        self.0.as_os_str()
    }
}

impl Drop for Scratch {
    fn drop(&mut self) {
        if !std::thread::panicking() {
            let _ = std::fs::remove_dir_all(&self.0);
        }
    }
}
