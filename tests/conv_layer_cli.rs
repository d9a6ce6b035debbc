//! The `conv_layer` example: one line per layer, in the core's path names; bad arguments
//! refused with a message that names them.

mod common;

use std::process::Command;

use common::*;

fn conv_layer(args: &[&str]) -> std::process::Output {
    Command::new(example_bin("conv_layer"))
        .args(args)
        .output()
        .unwrap()
}

#[test]
fn it_times_a_layer_on_the_path_the_core_takes() {
    // A 3x3 stride-1 layer on 25 Winograd tiles (its form from 16 up, on AVX-512), and a 1x1.
    for (args, want) in [
        (
            ["--c-in", "8", "--c-out", "16", "--kernel", "3"],
            "layer 8->16 k3x3 s1 @20x20",
        ),
        (
            ["--c-in", "8", "--c-out", "16", "--kernel", "1"],
            "layer 8->16 k1x1 s1 @20x20",
        ),
    ] {
        let out = conv_layer(&[&args[..], &["--size", "20x20", "--runs", "3"]].concat());
        let stdout = String::from_utf8_lossy(&out.stdout);
        assert!(
            out.status.success(),
            "{stdout}{}",
            String::from_utf8_lossy(&out.stderr)
        );
        assert!(stdout.starts_with(want), "{stdout}");
        assert!(stdout.contains("precision=f32 path=") && stdout.contains("runs=3 median_ms="));
    }
}

#[test]
fn bad_arguments_are_named() {
    for (args, named) in [
        (
            &[
                "--c-in", "8", "--c-out", "16", "--kernel", "0", "--size", "8x8",
            ][..],
            "--kernel",
        ),
        (
            &[
                "--c-in", "8", "--c-out", "16", "--kernel", "3", "--size", "8",
            ][..],
            "--size",
        ),
        (
            &[
                "--c-in", "8", "--c-out", "16", "--kernel", "9", "--pad", "0", "--size", "4x4",
            ][..],
            "a 9x9 convolution (padding 0) over a 4x4 input",
        ),
        (
            &[
                "--c-in",
                "8",
                "--c-out",
                "16",
                "--kernel",
                "3",
                "--size",
                "8x8",
                "--precision",
                "f16",
            ][..],
            "--precision f16 runs on wgpu only",
        ),
    ] {
        let out = conv_layer(args);
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success(), "{args:?} was accepted");
        assert!(stderr.contains(named), "{args:?}: {stderr}");
    }
}
