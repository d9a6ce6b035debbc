//! Synthetic haze over a real frame with the vessel at its waterline (`haze::fit`): the
//! transmission at the vessel is the depth map's, at the range the waterline says; and, where
//! the paper's data is beside the clone, haze fitted to its real hazy frames.

mod common;

use common::*;
use usv_vision::device::select_device;
use usv_vision::haze::fit::{SeaCamera, fit, horizon_row, vessel_depth};
use usv_vision::haze::{Depth, HazeConfig, KOSCHMIEDER, Weather, synthesize};
use usv_vision::sim::{CameraPose, Dhow, DhowConfig, Pose, Renderer};
use usv_vision::train::data::PairedDataset;
use usv_vision::yolo::Detector;

/// Hazes `frame` with its vessel in `bbox`, and checks the transmission at the vessel's
/// pixels against the waterline's distance; returns that distance.
fn check_vessel(frame: &image::RgbImage, camera: &SeaCamera, bbox: [f32; 4], v: f32) -> f32 {
    let depth = vessel_depth(camera, frame, Some(bbox)).unwrap();
    let waterline = camera.sea_distance(bbox[3]);
    let haze = HazeConfig::new(Weather::Fog, v);
    let hazed = synthesize(frame, &Depth::Map(depth.clone()), &haze).unwrap();
    let want = (-KOSCHMIEDER / v * waterline).exp();
    let w = frame.width() as usize;
    let (mut vessel, mut sky) = (0, 0);
    for y in bbox[1] as usize..bbox[3] as usize {
        for x in bbox[0] as usize..bbox[2] as usize {
            let t = hazed.transmission[y * w + x];
            if depth[y * w + x] == waterline {
                assert!((t - want).abs() < 1e-6, "({x}, {y}): t {t}, want {want}");
                vessel += 1;
            } else if y < camera.horizon_row as usize {
                assert_eq!(t, 0.0, "({x}, {y}): sky in the box");
                sky += 1;
            }
        }
    }
    eprintln!(
        "vessel: {vessel} px at the waterline's {waterline:.0} m (t = {want:.3}), {sky} px of sky in its box"
    );
    assert!(vessel > 20, "only {vessel} vessel pixels");
    waterline
}

#[test]
fn the_vessel_is_hazed_at_the_range_of_its_waterline() {
    // A rendered dhow at a known range, from the level MBZIRC camera.
    let renderer = Renderer::default();
    let cam = &renderer.camera;
    let dhow = Dhow::new(DhowConfig::default()).unwrap();
    for range in [60.0, 120.0] {
        let target = Pose {
            x: range,
            y: 0.0,
            yaw: 1.2,
        };
        let frame = renderer
            .render(&CameraPose::default(), &target, &dhow, None, 1)
            .unwrap();
        let bbox = frame.truth.expect("the dhow is in view");
        // The level camera's horizon is its centre row.
        let camera = SeaCamera {
            horizon_row: cam.height as f32 / 2.0,
            fy: cam.focal_px(),
            height_m: cam.height_m,
        };
        let waterline = check_vessel(&frame.clear, &camera, bbox, 150.0);
        // The hull's beam puts its nearest waterline a few metres short of its centre.
        assert!(
            (waterline - range).abs() < 0.15 * range,
            "waterline {waterline} m for a dhow {range} m away"
        );
    }
}

#[test]
fn haze_fitted_to_the_papers_frames_has_their_colour_and_hazes_the_vessel_at_its_waterline() {
    let Some(data) = shared_data() else {
        return;
    };
    let detector = Detector::load(yolov5s_weights(), &select_device("cpu").unwrap()).unwrap();
    for (dir, weather) in [("Foggy", Weather::Fog), ("Sand_Storm", Weather::Sand)] {
        let set = PairedDataset::open(&data.join(dir), None, Some(&(51..=62))).unwrap();
        let clear: Vec<_> = set.pairs.iter().map(|p| p.clear.clone()).collect();
        let hazy: Vec<_> = set.pairs.iter().map(|p| p.hazy.clone()).collect();
        let frame = &clear[0];
        let camera = SeaCamera {
            horizon_row: horizon_row(frame).unwrap(),
            fy: 554.3 * frame.width() as f32 / 640.0,
            height_m: 0.96,
        };
        let fitted = fit(weather, &clear, &hazy, camera).unwrap();
        let [top, bottom] = fitted.airlight;
        eprintln!(
            "{dir}: horizon row {}, visibility {:.0} m, airlight {top:?} -> {bottom:?}",
            camera.horizon_row, fitted.visibility_m
        );
        // The paper's frames: the horizon about 82 % down the frame, a visibility of tens to
        // hundreds of metres (the whole training half fits fog 347 m, sand 235 m).
        assert!((680.0..715.0).contains(&camera.horizon_row), "{camera:?}");
        let v = fitted.visibility_m;
        assert!((50.0..1000.0).contains(&v), "visibility {v} m");
        match weather {
            // Grey fog; brown dust (red over green over blue).
            Weather::Fog => assert!((top[0] - top[2]).abs() < 0.05, "{top:?}"),
            Weather::Sand => assert!(top[0] > top[1] && top[1] > top[2], "{top:?}"),
            Weather::Clear => unreachable!("the dataset's conditions are fog and sand"),
        }
        let boat = detector.class_id("boat");
        let vessel = clear
            .iter()
            .find_map(|f| {
                let d = detector.detect(f).unwrap();
                let b = d.into_iter().find(|d| Some(d.class_id) == boat)?;
                Some((f, b.bbox))
            })
            .expect("a boat in the clear frames");
        check_vessel(vessel.0, &camera, vessel.1, fitted.visibility_m);
    }
}
