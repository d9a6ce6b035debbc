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

/// `--layout blocked` and `--cold`: the blocked path's line where the CPU has AVX-512, a
/// message naming what it needs elsewhere and for input channels out of whole blocks.
#[test]
fn it_times_a_layer_on_blocked_images_and_with_cold_caches() {
    let args = [
        "--c-in", "16", "--c-out", "32", "--kernel", "3", "--stride", "2", "--size", "40x40",
        "--runs", "2", "--layout", "blocked", "--cold",
    ];
    let out = conv_layer(&args);
    let (stdout, stderr) = (
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr),
    );
    if usv_vision::conv::Isa::detect() == usv_vision::conv::Isa::Avx512 {
        assert!(out.status.success(), "{stdout}{stderr}");
        assert!(
            stdout.starts_with("layer 16->32 k3x3 s2 @40x40")
                && stdout.contains("path=Blocked layout=blocked caches=cold runs=2"),
            "{stdout}"
        );
    } else {
        assert!(
            !out.status.success() && stderr.contains("AVX-512"),
            "{stderr}"
        );
        println!("no AVX-512 here: --layout blocked refused ({stderr})");
    }
    let mut narrow = args;
    narrow[1] = "8";
    let out = conv_layer(&narrow);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success() && stderr.contains("blocks of 16"),
        "{stderr}"
    );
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
