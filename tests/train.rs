//! Training the dehazing GAN: end to end, resumable exactly, clear errors on bad data, and the
//! shipped weights.

mod common;

use common::*;
use usv_vision::Error;
use usv_vision::dehaze::{Dehaze, GanDehazer, Generator};
use usv_vision::device::select_device;
use usv_vision::imageio::load_rgb;
use usv_vision::precision::Precision;
use usv_vision::train::data::PairedDataset;
use usv_vision::train::{TrainConfig, Trainer};

/// burn's random generator is global to the process and training steps draw from it: tests
/// that compare runs step for step must not share it with other trainers. Each test of this
/// file holds this while it trains.
static ONE_TRAINER: std::sync::Mutex<()> = std::sync::Mutex::new(());

fn one_trainer() -> std::sync::MutexGuard<'static, ()> {
    ONE_TRAINER.lock().unwrap_or_else(|e| e.into_inner())
}

fn config() -> TrainConfig {
    TrainConfig {
        size: (96, 96),
        seed: 5,
        ..TrainConfig::default()
    }
}

#[test]
fn training_runs_resumes_exactly_and_writes_pytorch_named_weights() {
    let _one = one_trainer();
    let dir = scratch("train");
    tiny_dataset(&dir.join("data"));
    let data = PairedDataset::open(&dir.join("data"), Some(&(3..=3)), None).unwrap();
    assert_eq!(
        data.pairs.iter().map(|p| p.index).collect::<Vec<_>>(),
        [1, 2],
        "frame 3 held out"
    );
    let device = select_device("cpu").unwrap();

    // Two epochs straight through.
    let mut straight = Trainer::new(config(), None, &device).unwrap();
    for _ in 0..2 {
        straight.epoch(&data, |_| {}).unwrap();
    }
    // One epoch, a checkpoint, a fresh process state, the second epoch.
    let mut first = Trainer::new(config(), None, &device).unwrap();
    first.epoch(&data, |_| {}).unwrap();
    let ckpt = dir.join("run.ckpt.safetensors");
    first.save_checkpoint(&ckpt).unwrap();
    drop(first);
    let mut resumed = Trainer::resume(&ckpt, None, &device).unwrap();
    assert_eq!(resumed.epoch, 1);
    resumed.epoch(&data, |_| {}).unwrap();

    assert_eq!(straight.history.len(), 4);
    assert_eq!(
        resumed.history, straight.history,
        "resumed losses differ from an uninterrupted run"
    );
    let (a, b) = (
        generator_values(&straight, false),
        generator_values(&resumed, false),
    );
    assert_eq!(a.len(), b.len());
    let diff = max_abs_diff(&a, &b);
    assert!(diff == 0.0, "resumed weights differ by {diff}");

    // The generator file loads back, and the losses are written as CSV and a plot.
    let out = dir.join("g.safetensors");
    resumed.save_generator(&out, true).unwrap();
    let g = GanDehazer::new(Generator::load(&out, &device).unwrap(), &device);
    let frame = load_rgb(dir.join("data/Hazed/1_indoor_hazy.jpg")).unwrap();
    assert_eq!(g.dehaze(&frame).unwrap().dimensions(), frame.dimensions());
    let csv = resumed.history_csv();
    assert_eq!(csv.lines().count(), 5);
    assert!(csv.starts_with("epoch,step,g_loss,d_loss"));
    let plot = resumed.loss_figure().to_image().unwrap();
    assert!(
        plot.pixels().any(|p| p.0 == [220, 50, 47]),
        "generator curve drawn"
    );
}

#[test]
fn a_bf16_run_trains_apart_from_f32_and_resumes_exactly_in_bf16() {
    let _one = one_trainer();
    let (dir, data, device) = tiny_training_set("train-bf16");
    let bf16 = TrainConfig {
        precision: Precision::Bf16,
        ..config()
    };
    let mut straight = Trainer::new(bf16.clone(), None, &device).unwrap();
    for _ in 0..2 {
        straight.epoch(&data, |_| {}).unwrap();
    }
    let mut first = Trainer::new(bf16.clone(), None, &device).unwrap();
    first.epoch(&data, |_| {}).unwrap();
    let ckpt = dir.join("bf16.ckpt.safetensors");
    first.save_checkpoint(&ckpt).unwrap();
    drop(first);
    let mut resumed = Trainer::resume(&ckpt, None, &device).unwrap();
    assert_eq!(
        resumed.config.precision,
        Precision::Bf16,
        "the checkpoint keeps it"
    );
    resumed.epoch(&data, |_| {}).unwrap();
    assert_eq!(
        resumed.history, straight.history,
        "resumed bf16 losses differ from an uninterrupted run"
    );
    let diff = max_abs_diff(
        &generator_values(&straight, false),
        &generator_values(&resumed, false),
    );
    assert!(diff == 0.0, "resumed bf16 weights differ by {diff}");
    // The same seed in f32: the products' rounding moves the losses from the first step on,
    // a little.
    let mut f32_run = Trainer::new(config(), None, &device).unwrap();
    f32_run.epoch(&data, |_| {}).unwrap();
    let (a, b) = (f32_run.history[0].g, straight.history[0].g);
    assert!(
        a != b && ((a - b) / a).abs() < 0.05,
        "step 1's generator loss: f32 {a}, bf16 {b}"
    );
    // bf16 trains on the CPU core only.
    let ndarray = select_device("ndarray").unwrap();
    let err = match Trainer::new(bf16, None, &ndarray) {
        Ok(_) => panic!("a bf16 trainer on ndarray"),
        Err(e) => e.to_string(),
    };
    assert!(err.contains("flex"), "{err}");
}

#[test]
fn the_core_operations_train_as_burns_own_do() {
    // The core's convolutions, BatchNorms and LeakyReLUs against burn's operations, through the
    // whole trainer: the same losses at the first step (the same weights and batch), and a
    // second step that stays close (Adam's first update is about lr * sign(g), so the two runs
    // part only where a gradient is near zero).
    let _one = one_trainer();
    let dir = scratch("train-paths");
    tiny_dataset(&dir.join("data"));
    let data = PairedDataset::open(&dir.join("data"), Some(&(3..=3)), None).unwrap();
    let device = select_device("cpu").unwrap();
    let run = || {
        let mut trainer = Trainer::new(config(), None, &device).unwrap();
        trainer.epoch(&data, |_| {}).unwrap();
        trainer.history
    };
    let core = run();
    let burn = usv_vision::cpu::with_burn_operations(run);
    assert_eq!(core.len(), 2);
    // Bit-equal losses would mean the core never ran: its rounding is not burn's.
    assert_ne!(core, burn, "the core's operations ran");
    for (step, tolerance) in [(0, 1e-5), (1, 2e-3)] {
        let (c, b) = (&core[step], &burn[step]);
        for (term, c, b) in [("G", c.g, b.g), ("D", c.d, b.d), ("L1", c.l1, b.l1)] {
            let relative = (c - b).abs() / b.abs().max(1e-6);
            assert!(
                relative < tolerance,
                "step {}: {term} {c} on the core, {b} on burn's operations",
                step + 1
            );
        }
    }
}

#[test]
fn lossless_pairs_are_read_and_a_frame_in_both_formats_is_an_error() {
    let dir = scratch("train-png");
    tiny_dataset(&dir);
    let jpeg = PairedDataset::open(&dir, None, None).unwrap();
    // Frame 2 as PNGs: read back pixel for pixel, beside the JPEG pairs.
    for (sub, stem) in [("Clear", "2_indoor_GT"), ("Hazed", "2_indoor_hazy")] {
        let jpg = dir.join(format!("{sub}/{stem}.jpg"));
        load_rgb(&jpg)
            .unwrap()
            .save(dir.join(format!("{sub}/{stem}.png")))
            .unwrap();
        std::fs::remove_file(jpg).unwrap();
    }
    let mixed = PairedDataset::open(&dir, None, None).unwrap();
    assert_eq!(mixed.pairs.len(), 3);
    assert!(mixed.pairs[1].hazy_path.ends_with("2_indoor_hazy.png"));
    assert_eq!(mixed.pairs[1].hazy, jpeg.pairs[1].hazy);
    assert_eq!(mixed.pairs[1].clear, jpeg.pairs[1].clear);
    std::fs::copy(
        dir.join("Hazed/2_indoor_hazy.png"),
        dir.join("Hazed/2_indoor_hazy.jpg"),
    )
    .unwrap();
    let e = PairedDataset::open(&dir, None, None).unwrap_err();
    assert!(
        matches!(e, Error::BadImage { .. }) && e.to_string().contains("frame 2 is also"),
        "{e}"
    );
}

#[test]
fn vessel_boxes_are_read_and_weight_the_pixel_terms_inside_them_alone() {
    let _one = one_trainer();
    let dir = scratch("train-boxes");
    tiny_dataset(&dir);
    let device = select_device("cpu").unwrap();
    let with_boxes = |rows: &str| {
        std::fs::write(dir.join("boxes.csv"), format!("n,x1,y1,x2,y2\n{rows}")).unwrap();
        PairedDataset::open(&dir, None, Some(&(1..=1)))
    };
    let first_terms = |rows: &str, vessel_weight: f32| {
        let data = with_boxes(rows).unwrap();
        let config = TrainConfig {
            vessel_weight,
            ..config()
        };
        let mut t = Trainer::new(config, None, &device).unwrap();
        t.epoch(&data, |_| {}).unwrap();
        (t.history[0].l1, t.history[0].mse)
    };
    let half = with_boxes("1,0,0,48,80\n\n3,1,2,3,4\n").unwrap();
    assert_eq!(half.pairs[0].vessel, Some([0.0, 0.0, 48.0, 80.0]));

    let plain = first_terms("", 0.0);
    // The same first step (same weights, same draws): a box holding no pixel centre changes
    // nothing, a box over the whole 96x80 frame scales the L1 and the MSE by 1 + W, half of it
    // by less.
    assert_eq!(first_terms("1,10,10,10,10\n", 10.0), plain);
    let ratios = |rows: &str| {
        let (l1, mse) = first_terms(rows, 10.0);
        [l1 / plain.0, mse / plain.1]
    };
    for whole in ratios("1,0,0,96,80\n") {
        assert!((whole - 11.0).abs() < 1e-3, "whole-frame box: x{whole}");
    }
    for part in ratios("1,0,0,48,80\n") {
        assert!(part > 1.01 && part < 10.99, "half-frame box: x{part}");
    }

    for (rows, says) in [
        ("1,0,0,x,80\n", "boxes.csv line 2"),
        ("1,5,0,1,1\n", "is not x1 <= x2"),
        ("1,0,0,1,1\n1,0,0,2,2\n", "second box"),
        ("4,0,0,1,1\n", "frame 4, which has no pair"),
    ] {
        let e = with_boxes(rows).unwrap_err().to_string();
        assert!(e.contains(says), "{rows:?}: {e}");
    }
}

#[test]
fn the_refinement_layers_step_at_their_own_learning_rate() {
    let _one = one_trainer();
    use burn::module::Module;
    use usv_vision::dehaze::generator::GeneratorNames;
    use usv_vision::train::REFINE_LAYERS;
    let dir = scratch("train-refine-lr");
    tiny_dataset(&dir);
    let data = PairedDataset::open(&dir, None, Some(&(1..=1))).unwrap();
    let device = select_device("cpu").unwrap();
    let weights = |t: &Trainer| {
        usv_vision::weights::state_dict(&t.generator.valid(), &GeneratorNames).unwrap()
    };
    // One step from the same seeded weights at scale 1 and 10: Adam's first step is about
    // lr * sign(grad) per weight, so the refinement layers move 10x as far, the rest alike.
    let moved = |refine_lr_scale: f64| {
        let config = TrainConfig {
            refine_lr_scale,
            ..config()
        };
        let mut t = Trainer::new(config, None, &device).unwrap();
        let before = weights(&t);
        t.epoch(&data, |_| {}).unwrap();
        before
            .into_iter()
            .zip(weights(&t))
            .filter(|(b, _)| !b.0.contains("running_") && !b.0.contains("num_batches"))
            .map(|(b, a)| {
                let step: Vec<f32> = a.2.iter().zip(&b.2).map(|(x, y)| x - y).collect();
                (b.0, step)
            })
            .collect::<Vec<_>>()
    };
    let (plain, scaled) = (moved(1.0), moved(10.0));
    let mut refine = 0;
    for ((name, p), (_, s)) in plain.iter().zip(&scaled) {
        let norm = |v: &[f32]| v.iter().map(|x| (*x as f64).powi(2)).sum::<f64>().sqrt();
        let ratio = norm(s) / norm(p);
        if REFINE_LAYERS.iter().any(|l| name.starts_with(l)) {
            refine += 1;
            assert!((ratio - 10.0).abs() < 0.05, "{name}: moved x{ratio}");
        } else {
            assert_eq!(p, s, "{name} moved differently");
        }
    }
    assert_eq!(refine, 4, "conv_refin and refout, weight and bias");
    let bad = TrainConfig {
        refine_lr_scale: 0.0,
        ..config()
    };
    assert!(Trainer::new(bad, None, &device).is_err());
}

#[test]
fn a_partly_frozen_generator_trains_its_tail_alone_and_resumes_exactly() {
    let _one = one_trainer();
    use burn::module::Module;
    use usv_vision::dehaze::discriminator::DiscriminatorNames;
    use usv_vision::dehaze::generator::{GeneratorNames, Tail};
    use usv_vision::weights::state_dict;
    let (dir, data, device) = tiny_training_set("train-tail");
    let nets = |t: &Trainer| {
        let g = state_dict(&t.generator.valid(), &GeneratorNames).unwrap();
        (
            g,
            state_dict(&t.discriminator.valid(), &DiscriminatorNames).unwrap(),
        )
    };
    for (tail, adv_weight) in [(Tail::Half, 0.0), (Tail::Refinement, 0.5)] {
        let config = TrainConfig {
            train_only: Some(tail),
            adv_weight,
            ..config()
        };
        let mut straight = Trainer::new(config.clone(), None, &device).unwrap();
        let (g0, d0) = nets(&straight);
        straight.epoch(&data, |_| {}).unwrap();
        let ckpt = dir.join(format!("{tail:?}.ckpt.safetensors"));
        straight.save_checkpoint(&ckpt).unwrap();
        let (g1, d1) = nets(&straight);
        let mut moved = std::collections::BTreeSet::new();
        for ((name, _, before), (_, _, after)) in g0.iter().zip(&g1) {
            let layer = tail.layers().iter().find(|l| name.starts_with(*l));
            match layer {
                Some(l) if before != after => {
                    moved.insert(*l);
                }
                Some(_) => {}
                None => assert_eq!(before, after, "{tail:?}: frozen {name} moved"),
            }
        }
        assert_eq!(
            moved.len(),
            tail.layers().len(),
            "{tail:?}: moved only {moved:?}"
        );
        assert_eq!(
            d0 == d1,
            adv_weight == 0.0,
            "{tail:?}: the discriminator trains iff adv > 0"
        );

        straight.epoch(&data, |_| {}).unwrap();
        let mut resumed = Trainer::resume(&ckpt, None, &device).unwrap();
        assert_eq!(resumed.config.train_only, Some(tail));
        resumed.epoch(&data, |_| {}).unwrap();
        assert_eq!(resumed.history, straight.history, "{tail:?}");
        let (a, b) = (nets(&resumed), nets(&straight));
        let differ: Vec<_> =
            a.0.iter()
                .zip(&b.0)
                .chain(a.1.iter().zip(&b.1))
                .filter(|((_, _, x), (_, _, y))| x != y)
                .map(|((name, _, _), _)| name)
                .collect();
        assert!(
            a == b && differ.is_empty(),
            "{tail:?}: resumed weights differ: {differ:?}"
        );
    }
}

#[test]
fn a_margin_run_pads_the_input_scores_the_frame_and_resumes_exactly() {
    let _one = one_trainer();
    let (dir, data, device) = tiny_training_set("train-margin");
    let run = |margin| {
        let config = TrainConfig { margin, ..config() };
        let mut t = Trainer::new(config, None, &device).unwrap();
        t.epoch(&data, |_| {}).unwrap();
        t
    };
    let (bare, padded) = (run(false), run(true));
    assert!(
        padded
            .history
            .iter()
            .all(|l| l.g.is_finite() && l.l1.is_finite())
    );
    // The same seed and frames: only the margin differs, so the generator saw other inputs.
    assert_ne!(bare.history, padded.history, "the margin changed nothing");
    let ckpt = dir.join("margin.ckpt.safetensors");
    padded.save_checkpoint(&ckpt).unwrap();
    let mut straight = padded;
    straight.epoch(&data, |_| {}).unwrap();
    let mut resumed = Trainer::resume(&ckpt, None, &device).unwrap();
    assert!(resumed.config.margin);
    resumed.epoch(&data, |_| {}).unwrap();
    assert_eq!(resumed.history, straight.history);
}

#[test]
fn an_edge_run_scores_the_cut_frame_against_the_whole_and_resumes_exactly() {
    let _one = one_trainer();
    let (dir, data, device) = tiny_training_set("train-edge");
    // The cut frame must keep the 48 lines the term reads, at a multiple of 32.
    let small = TrainConfig {
        edge_weight: 1.0,
        ..config()
    };
    match Trainer::new(small, None, &device) {
        Err(Error::InvalidConfig(m)) => assert!(m.contains("edge term"), "{m}"),
        other => panic!("a 96 px frame for the edge term: {:?}", other.err()),
    }
    let run = |edge_weight| {
        let config = TrainConfig {
            size: (128, 128),
            edge_weight,
            ..config()
        };
        let mut t = Trainer::new(config, None, &device).unwrap();
        t.epoch(&data, |_| {}).unwrap();
        t
    };
    let (plain, edged) = (run(0.0), run(1.0));
    assert!(plain.history.iter().all(|l| l.edge == 0.0));
    // A generator just initialised answers where the frame ends: the term reads it.
    assert!(
        edged
            .history
            .iter()
            .all(|l| l.edge.is_finite() && l.edge > 0.0),
        "{:?}",
        edged.history
    );
    assert_ne!(
        generator_values(&plain, true),
        generator_values(&edged, true),
        "the edge term moved no weight"
    );
    let ckpt = dir.join("edge.ckpt.safetensors");
    edged.save_checkpoint(&ckpt).unwrap();
    let mut straight = edged;
    straight.epoch(&data, |_| {}).unwrap();
    let mut resumed = Trainer::resume(&ckpt, None, &device).unwrap();
    assert_eq!(resumed.config.edge_weight, 1.0);
    resumed.epoch(&data, |_| {}).unwrap();
    assert_eq!(resumed.history, straight.history);
}

#[test]
fn bad_training_data_is_reported_by_name() {
    let dir = scratch("train-bad");
    tiny_dataset(&dir);
    std::fs::remove_file(dir.join("Hazed/2_indoor_hazy.jpg")).unwrap();
    let e = PairedDataset::open(&dir, None, None)
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("2_indoor_GT.jpg") && e.contains("2_indoor_hazy.jpg"),
        "{e}"
    );

    std::fs::write(dir.join("Hazed/2_indoor_hazy.jpg"), b"not a jpeg").unwrap();
    let e = PairedDataset::open(&dir, None, None).unwrap_err();
    assert!(
        matches!(e, Error::BadImage { .. }) && e.to_string().contains("2_indoor_hazy.jpg"),
        "{e}"
    );

    let empty = scratch("train-empty");
    std::fs::create_dir_all(empty.join("Clear")).unwrap();
    std::fs::create_dir_all(empty.join("Hazed")).unwrap();
    assert!(
        PairedDataset::open(&empty, None, None)
            .unwrap_err()
            .to_string()
            .contains("no N_indoor_GT.jpg")
    );
    let e = PairedDataset::open(&dir.join("missing"), None, None).unwrap_err();
    assert!(matches!(e, Error::Io { .. }), "{e}");

    let bad = TrainConfig {
        size: (100, 64),
        ..TrainConfig::default()
    };
    assert!(Trainer::new(bad, None, &select_device("cpu").unwrap()).is_err());
}

#[test]
fn loss_curves_draws_runs_side_by_side_and_names_a_bad_line() {
    let dir = scratch("loss-curves");
    let csv = "epoch,step,g_loss,d_loss,l1,mse,adv,det,det_head,seam,edge\n";
    let rows = |scale: f32| -> String {
        (1..=20)
            .map(|s| format!("1,{s},{},{},0,0,0,0,0,0,0\n", scale / s as f32, 1.0 + scale))
            .collect()
    };
    let (a, b, bad) = (dir.join("a.csv"), dir.join("b.csv"), dir.join("bad.csv"));
    std::fs::write(&a, format!("{csv}{}", rows(1.0))).unwrap();
    std::fs::write(&b, format!("{csv}{}", rows(2.0))).unwrap();
    std::fs::write(&bad, format!("{csv}1,1,0.5,x,0,0,0,0,0,0,0\n")).unwrap();
    let out = dir.join("both.png");
    let run = |runs: &[String]| {
        std::process::Command::new(example_bin("loss_curves"))
            .arg("--out")
            .arg(&out)
            .args(runs)
            .output()
            .unwrap()
    };
    let spec = |label: &str, p: &std::path::Path| format!("{label}={}", p.display());
    let ok = run(&[spec("old", &a), spec("new", &b)]);
    assert!(
        ok.status.success(),
        "{}",
        String::from_utf8_lossy(&ok.stderr)
    );
    let picture = image::open(&out).unwrap();
    assert_eq!((picture.width(), picture.height()), (1240, 460));
    let failed = run(&[spec("bad", &bad)]);
    let err = String::from_utf8_lossy(&failed.stderr);
    assert!(
        !failed.status.success() && err.contains("bad.csv, line 2") && err.contains("d_loss"),
        "{err}"
    );
    let failed = run(&[a.display().to_string()]);
    let err = String::from_utf8_lossy(&failed.stderr);
    assert!(
        !failed.status.success() && err.contains("LABEL=FILE"),
        "{err}"
    );
}
