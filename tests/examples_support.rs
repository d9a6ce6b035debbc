//! The examples' shared helpers (examples/support), which only the examples use.

#[path = "../examples/support/mod.rs"]
mod support;

use std::path::Path;

#[test]
fn colliding_stems_are_refused() {
    let dir = Path::new("out");
    let ok = support::output_paths(dir, &["a/x.jpg".into(), "b/y.jpg".into()], ".png").unwrap();
    assert_eq!(ok, [dir.join("x.png"), dir.join("y.png")]);
    let e = support::output_paths(dir, &["a/x.jpg".into(), "b/x.png".into()], ".png").unwrap_err();
    assert!(
        e.to_string().contains("a/x.jpg") && e.to_string().contains("b/x.png"),
        "{e}"
    );
}
