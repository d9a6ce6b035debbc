//! The models and the pipeline cross threads: detection from several threads at once gives
//! the single-threaded results, and a camera thread and a control thread share one pipeline.

mod common;

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};

use usv_vision::dehaze::{DarkChannelPrior, Dehazer, GanDehazer, Generator};
use usv_vision::device::select_device;
use usv_vision::imageio::load_rgb;
use usv_vision::pipeline::Pipeline;
use usv_vision::servo::{Odometry, Servo, ServoConfig};
use usv_vision::sim::{CameraPose, Dhow, DhowConfig, Pose, Renderer};
use usv_vision::yolo::{Detection, Detector, Yolov5};

use common::*;

fn send_sync<T: Send + Sync>() {}

#[test]
fn models_and_pipeline_are_send_and_sync() {
    send_sync::<Detector>();
    send_sync::<Yolov5>();
    send_sync::<Generator>();
    send_sync::<GanDehazer>();
    send_sync::<DarkChannelPrior>();
    send_sync::<Dehazer>();
    send_sync::<Servo>();
    send_sync::<Pipeline>();
}

fn same(a: &[Detection], b: &[Detection], label: &str) {
    assert_eq!(a.len(), b.len(), "{label}: {a:?} vs {b:?}");
    for (x, y) in a.iter().zip(b) {
        assert_eq!(x.class_id, y.class_id, "{label}");
        assert!(
            (x.confidence - y.confidence).abs() < 1e-5,
            "{label}: {x:?} {y:?}"
        );
        assert!(iou(&x.bbox, &y.bbox) > 0.9999, "{label}: {x:?} {y:?}");
    }
}

#[test]
fn concurrent_detection_equals_single_threaded() {
    let detector = Detector::load(yolov5s_weights(), &select_device("cpu").unwrap()).unwrap();
    let images: Vec<_> = ["dog.png", "horses.png", "person.png", "giraffe.png"]
        .iter()
        .map(|n| load_rgb(fixture(&format!("yolo/images/{n}"))).unwrap())
        .collect();
    let expected: Vec<Vec<Detection>> =
        images.iter().map(|i| detector.detect(i).unwrap()).collect();
    assert!(expected.iter().all(|d| !d.is_empty()));
    std::thread::scope(|s| {
        let handles: Vec<_> = (0..4)
            .map(|t| {
                let (detector, images) = (&detector, &images);
                // Each thread walks the images from a different start, twice.
                s.spawn(move || {
                    (0..2 * images.len())
                        .map(|k| {
                            let i = (k + t) % images.len();
                            (i, detector.detect(&images[i]).unwrap())
                        })
                        .collect::<Vec<_>>()
                })
            })
            .collect();
        for (t, h) in handles.into_iter().enumerate() {
            for (i, got) in h.join().unwrap() {
                same(&got, &expected[i], &format!("thread {t} image {i}"));
            }
        }
    });
}

#[test]
fn a_camera_thread_and_a_control_thread_share_one_pipeline() {
    let detector = Detector::load(yolov5s_weights(), &select_device("cpu").unwrap()).unwrap();
    let pipeline = Arc::new(Mutex::new(Pipeline::new(
        Dehazer::None,
        detector,
        Servo::new(ServoConfig::default()).unwrap(),
    )));
    let renderer = Renderer::default();
    let dhow = Dhow::new(DhowConfig::default()).unwrap();
    let target = Pose {
        x: 90.0,
        y: 10.0,
        yaw: 1.4,
    };
    // Three frames of the same view with their own camera noise: a repeated frame would be
    // stale (a frozen camera), and perceived as nothing new.
    let frames: Vec<_> = (1..=3)
        .map(|noise| {
            renderer
                .render(&CameraPose::default(), &target, &dhow, None, noise)
                .unwrap()
                .image
        })
        .collect();
    let done = Arc::new(AtomicBool::new(false));
    let camera = {
        let (p, done) = (Arc::clone(&pipeline), Arc::clone(&done));
        std::thread::spawn(move || {
            for frame in &frames {
                let seen = p.lock().unwrap().perceive(frame).unwrap();
                assert!(seen.observation.target.is_some() && !seen.stale);
            }
            done.store(true, Ordering::SeqCst);
        })
    };
    let control = {
        let (p, done) = (Arc::clone(&pipeline), Arc::clone(&done));
        std::thread::spawn(move || {
            let mut commands = Vec::new();
            let mut after = 0;
            while after < 5 {
                commands.push(
                    p.lock()
                        .unwrap()
                        .control(Odometry::default(), 0.05)
                        .unwrap(),
                );
                std::thread::sleep(std::time::Duration::from_millis(2));
                after += done.load(Ordering::SeqCst) as usize;
            }
            commands
        })
    };
    camera.join().unwrap();
    let commands = control.join().unwrap();
    assert!(
        commands
            .iter()
            .all(|c| c.thrust.left_n.is_finite() && c.thrust.right_n.is_finite())
    );
    // Once the camera saw the target left of the bow (y = 10 m), the servo turned left.
    let last = commands.last().unwrap();
    assert!(
        last.pixel_error_px.unwrap() > 0.0 && last.yaw_rate_cmd > 0.0,
        "{last:?}"
    );
}
