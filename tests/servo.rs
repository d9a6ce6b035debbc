//! The servo's parts against their specifications: PID step response, wind-up, limits and
//! bad time steps; the allocator's limits; target selection; arrival and the lost-target
//! policy with its events.

use usv_vision::Error;
use usv_vision::servo::{
    Arrival, Expected, Odometry, Pid, PidConfig, Servo, ServoConfig, ServoEvent, TargetSelector,
    Thrust, ThrustAllocator, TrackState,
};
use usv_vision::yolo::Detection;

/// A first-order plant `dx/dt = (gain * u - x) / tau`, integrated exactly over a step.
fn plant(x: f32, u: f32, gain: f32, tau: f32, dt: f32) -> f32 {
    let target = gain * u;
    target + (x - target) * (-dt / tau).exp()
}

#[test]
fn pid_step_response_settles_without_steady_state_error() {
    let mut pid = Pid::new(PidConfig::new(2.0, 1.5, 0.1, 10.0)).unwrap();
    let (dt, mut x, mut peak) = (0.01, 0.0f32, 0.0f32);
    let mut settled_at = None;
    for k in 0..3000 {
        let u = pid.update(1.0, x, dt).unwrap();
        x = plant(x, u, 1.0, 1.0, dt);
        peak = peak.max(x);
        if (x - 1.0).abs() > 0.02 {
            settled_at = None;
        } else if settled_at.is_none() {
            settled_at = Some(k as f32 * dt);
        }
    }
    assert!((x - 1.0).abs() < 1e-3, "final {x}");
    assert!(peak < 1.2, "overshoot to {peak}");
    let settled = settled_at.expect("settles within 2 %");
    assert!(settled < 6.0, "settles at {settled} s");
    // Pure proportional control of the same plant leaves the classic offset 1 / (1 + kp).
    let mut p = Pid::new(PidConfig::new(2.0, 0.0, 0.0, 10.0)).unwrap();
    let mut y = 0.0;
    for _ in 0..3000 {
        y = plant(y, p.update(1.0, y, dt).unwrap(), 1.0, 1.0, dt);
    }
    assert!((y - 2.0 / 3.0).abs() < 1e-3, "P-only {y}");
}

#[test]
fn anti_windup_releases_saturation_at_once() {
    // The plant can reach 0.5 at full output, the setpoint is 1: the integral must not grow
    // while saturated, so when the setpoint drops the output leaves the limit immediately.
    let config = PidConfig::new(1.0, 2.0, 0.0, 1.0);
    let mut pid = Pid::new(config.clone()).unwrap();
    let (dt, mut x) = (0.01, 0.0f32);
    for _ in 0..2000 {
        let u = pid.update(1.0, x, dt).unwrap();
        assert!((-1.0..=1.0).contains(&u));
        x = plant(x, u, 0.5, 0.5, dt);
    }
    assert!(
        pid.integral_term() <= 1.0 + 1e-4,
        "integral wound up to {}",
        pid.integral_term()
    );
    let mut steps_to_leave = None;
    for k in 0..500 {
        let u = pid.update(0.0, x, dt).unwrap();
        x = plant(x, u, 0.5, 0.5, dt);
        if u < 0.99 && steps_to_leave.is_none() {
            steps_to_leave = Some(k);
        }
    }
    assert!(
        steps_to_leave.unwrap() <= 5,
        "left saturation after {steps_to_leave:?} steps"
    );
    assert!(x.abs() < 0.02, "settles at the new setpoint, {x}");
    // The integral clamp bounds the term even when the output is not saturated.
    let mut clamped = Pid::new(PidConfig {
        integral_limit: Some(0.1),
        ..PidConfig::new(0.0, 5.0, 0.0, 10.0)
    })
    .unwrap();
    for _ in 0..1000 {
        clamped.update(1.0, 0.0, 0.01).unwrap();
    }
    assert!((clamped.integral_term() - 0.1).abs() < 1e-5);
}

#[test]
fn outputs_respect_limits_and_rate_limits() {
    let mut pid = Pid::new(PidConfig {
        output_limits: [-2.0, 3.0],
        rate_limit: Some(5.0),
        ..PidConfig::new(50.0, 10.0, 1.0, 1.0)
    })
    .unwrap();
    let dt = 0.02;
    let mut last: Option<f32> = None;
    for k in 0..400 {
        // A square wave of setpoints and a noisy measurement.
        let setpoint = if (k / 50) % 2 == 0 { 10.0 } else { -10.0 };
        let measurement = ((k * 7919) % 13) as f32 * 0.1;
        let u = pid.update(setpoint, measurement, dt).unwrap();
        assert!((-2.0..=3.0).contains(&u), "{u}");
        if let Some(l) = last {
            assert!((u - l).abs() <= 5.0 * dt + 1e-5, "rate {} per step", u - l);
        }
        last = Some(u);
    }
}

#[test]
fn derivative_acts_on_the_measurement_through_a_filter() {
    // A setpoint jump gives no derivative kick.
    let mut d_only = Pid::new(PidConfig::new(0.0, 0.0, 1.0, 100.0)).unwrap();
    d_only.update(0.0, 0.0, 0.01).unwrap();
    assert_eq!(d_only.update(5.0, 0.0, 0.01).unwrap(), 0.0);
    // A measurement step is differentiated, and the low-pass spreads it out.
    let mut raw = Pid::new(PidConfig {
        derivative_tau_s: 0.0,
        ..PidConfig::new(0.0, 0.0, 1.0, 1e6)
    })
    .unwrap();
    let mut filtered = Pid::new(PidConfig::new(0.0, 0.0, 1.0, 1e6)).unwrap();
    for pid in [&mut raw, &mut filtered] {
        pid.update(0.0, 0.0, 0.01).unwrap();
    }
    let kick_raw = raw.update(0.0, 1.0, 0.01).unwrap();
    let kick_filtered = filtered.update(0.0, 1.0, 0.01).unwrap();
    assert!((kick_raw + 100.0).abs() < 1e-3, "{kick_raw}");
    assert!(
        kick_filtered < 0.0 && kick_filtered > -10.0,
        "{kick_filtered}"
    );
}

#[test]
fn bad_time_steps_and_inputs_are_errors_and_leave_the_state_alone() {
    let config = PidConfig::new(1.0, 1.0, 0.5, 10.0);
    let mut a = Pid::new(config.clone()).unwrap();
    let mut b = Pid::new(config).unwrap();
    a.update(1.0, 0.2, 0.1).unwrap();
    b.update(1.0, 0.2, 0.1).unwrap();
    for dt in [0.0, -0.01, f32::NAN, f32::INFINITY, f32::NEG_INFINITY] {
        assert!(
            matches!(a.update(1.0, 0.3, dt), Err(Error::BadTimeStep(_))),
            "dt {dt}"
        );
    }
    for (sp, m) in [(f32::NAN, 0.0), (0.0, f32::INFINITY), (f32::MAX, -f32::MAX)] {
        assert!(a.update(sp, m, 0.1).is_err(), "{sp} {m}");
    }
    assert_eq!(
        a.update(1.0, 0.3, 0.1).unwrap(),
        b.update(1.0, 0.3, 0.1).unwrap()
    );
    // Configs that cannot be a controller are refused.
    for bad in [
        PidConfig::new(-1.0, 0.0, 0.0, 1.0),
        PidConfig::new(f32::NAN, 0.0, 0.0, 1.0),
        PidConfig::new(1.0, 0.0, 0.0, 0.0),
        PidConfig {
            rate_limit: Some(0.0),
            ..PidConfig::new(1.0, 0.0, 0.0, 1.0)
        },
    ] {
        assert!(matches!(Pid::new(bad), Err(Error::InvalidConfig(_))));
    }
    // The servo refuses them too.
    let mut servo = Servo::new(ServoConfig::default()).unwrap();
    assert!(matches!(
        servo.step(Odometry::default(), 0.0),
        Err(Error::BadTimeStep(_))
    ));
    let nan = Odometry {
        yaw_rate_rps: f32::NAN,
        surge_mps: 0.0,
    };
    assert!(servo.step(nan, 0.05).is_err());
}

#[test]
fn allocator_stays_in_limits_and_keeps_yaw_first() {
    let a = ThrustAllocator::default();
    let values = [
        -1e9f32, -5000.0, -1500.0, -300.0, 0.0, 250.0, 900.0, 1437.2, 3000.0, 1e9,
    ];
    for &surge in &values {
        for &moment in &values {
            let t = a.allocate(surge, moment).unwrap();
            for v in [t.left_n, t.right_n] {
                assert!((-1000.0..=718.6).contains(&v), "{surge} {moment} -> {t:?}");
            }
        }
    }
    // Full forward thrust requested with a turn: the turn is kept, the surge gives way.
    let t = a.allocate(5000.0, 500.0).unwrap();
    let (surge, moment) = a.wrench(t);
    assert!((moment - 500.0).abs() < 1e-2, "{moment}");
    assert!(surge < 1437.2 && surge > 1000.0);
    // Within the limits it is exact.
    let t = a.allocate(600.0, -200.0).unwrap();
    let (surge, moment) = a.wrench(t);
    assert!((surge - 600.0).abs() < 1e-3 && (moment + 200.0).abs() < 1e-3);
    assert!(a.allocate(f32::NAN, 0.0).is_err() && a.allocate(0.0, f32::INFINITY).is_err());
    assert_eq!(a.allocate(0.0, 0.0).unwrap(), Thrust::default());
}

fn det(class_id: usize, confidence: f32, bbox: [f32; 4]) -> Detection {
    Detection {
        class_id,
        class_name: format!("class{class_id}"),
        confidence,
        bbox,
    }
}

#[test]
fn target_selection_filters_class_then_follows_the_track_then_confidence() {
    let sel = TargetSelector::default();
    let boat_a = det(8, 0.5, [100.0, 200.0, 140.0, 240.0]);
    let boat_b = det(8, 0.9, [500.0, 200.0, 560.0, 250.0]);
    let plane = det(4, 0.99, [300.0, 100.0, 350.0, 150.0]);
    let faint = det(8, 0.1, [110.0, 200.0, 150.0, 240.0]);
    let broken = det(8, 0.95, [f32::NAN, 0.0, 10.0, 10.0]);
    let inverted = det(8, 0.97, [50.0, 50.0, 10.0, 10.0]);
    let all = [
        boat_a.clone(),
        boat_b.clone(),
        plane,
        faint,
        broken,
        inverted,
    ];
    // No track yet: the most confident valid boat.
    assert_eq!(sel.select(&all, Expected::Anywhere, 640.0), Some(&boat_b));
    // Tracking the left boat: continuity beats confidence.
    let last = Expected::Box([102.0, 201.0, 141.0, 239.0]);
    assert_eq!(sel.select(&all, last, 640.0), Some(&boat_a));
    // The tracked one is gone: no other box continues the track, however confident.
    assert_eq!(sel.select(&all[1..], last, 640.0), None);
    // Nor does one in the right place with another vessel's size.
    let nearer = det(8, 0.9, [90.0, 150.0, 170.0, 250.0]);
    assert_eq!(sel.select(std::slice::from_ref(&nearer), last, 640.0), None);
    // Nor one box round it and a vessel passing in front: as high, twice as wide.
    let merged = det(8, 0.9, [100.0, 200.0, 180.0, 240.0]);
    assert_eq!(sel.select(std::slice::from_ref(&merged), last, 640.0), None);
    let grown = det(8, 0.9, [99.0, 196.0, 147.0, 244.0]);
    assert_eq!(
        sel.select(std::slice::from_ref(&grown), last, 640.0),
        Some(&grown)
    );
    assert_eq!(sel.select(&all[2..3], Expected::Anywhere, 640.0), None);
    // A bearing only: the most confident boat near it, none elsewhere.
    let left = Expected::Column {
        column_px: 130.0,
        half_width_px: 60.0,
    };
    assert_eq!(sel.select(&all, left, 640.0), Some(&boat_a));
    let between = Expected::Column {
        column_px: 330.0,
        half_width_px: 60.0,
    };
    assert_eq!(sel.select(&all, between, 640.0), None);
}

#[test]
fn a_track_survives_the_detector_renaming_its_vessel_but_no_other_class_starts_one() {
    // YOLOv5 calls a dhow whose sail fills the frame an airplane.
    let sel = TargetSelector::default();
    let held = [200.0, 100.0, 400.0, 380.0];
    let renamed = det(4, 0.7, [205.0, 104.0, 402.0, 384.0]);
    let beside = det(4, 0.9, [330.0, 100.0, 530.0, 380.0]);
    let frame = [renamed.clone(), beside];
    assert_eq!(
        sel.select(&frame, Expected::Box(held), 640.0),
        Some(&renamed)
    );
    assert_eq!(sel.select(&frame, Expected::Anywhere, 640.0), None);
    let strict = TargetSelector {
        any_class_iou: None,
        ..TargetSelector::default()
    };
    assert_eq!(strict.select(&frame, Expected::Box(held), 640.0), None);
}

fn boat(cx: f32, height: f32) -> Detection {
    det(
        8,
        0.8,
        [
            cx - height / 2.0,
            240.0 - height / 2.0,
            cx + height / 2.0,
            240.0 + height / 2.0,
        ],
    )
}

const STILL: Odometry = Odometry {
    yaw_rate_rps: 0.0,
    surge_mps: 0.0,
};

#[test]
fn heading_command_turns_towards_the_target_and_speed_drops_near_it() {
    let mut servo = Servo::new(ServoConfig::default()).unwrap();
    // Target left of centre: positive error (cx - box), a left (positive) yaw-rate command,
    // and more right thrust than left.
    let obs = servo.observe(&[boat(200.0, 40.0)], (640, 480)).unwrap();
    assert_eq!(obs.pixel_error_px, Some(120.0));
    let cmd = servo.step(STILL, 0.05).unwrap();
    assert!(
        cmd.yaw_rate_cmd > 0.0 && cmd.thrust.right_n > cmd.thrust.left_n,
        "{cmd:?}"
    );
    assert_eq!(
        servo.take_events(),
        vec![ServoEvent::Acquired { time_s: 0.0 }]
    );
    // Turning left by the bearing carries the error to zero between frames.
    let bearing = (120.0f32 / 554.3).atan();
    let turned = servo
        .step(
            Odometry {
                yaw_rate_rps: bearing / 0.05,
                surge_mps: 0.0,
            },
            0.05,
        )
        .unwrap();
    assert!(turned.pixel_error_px.unwrap().abs() < 0.5, "{turned:?}");
    // Far (small box) -> cruise speed; near (range 60 m of a 15 m high vessel) -> slower.
    let mut far = Servo::new(ServoConfig::default()).unwrap();
    far.observe(&[boat(320.0, 40.0)], (640, 480)).unwrap();
    let far_cmd = far.step(STILL, 0.05).unwrap();
    let mut near = Servo::new(ServoConfig::default()).unwrap();
    near.observe(&[boat(320.0, 554.3 * 15.0 / 60.0)], (640, 480))
        .unwrap();
    let near_cmd = near.step(STILL, 0.05).unwrap();
    assert!((far_cmd.speed_cmd - 2.5).abs() < 1e-4, "{far_cmd:?}");
    assert!(
        near_cmd.speed_cmd < 2.0 && near_cmd.speed_cmd > 0.8,
        "{near_cmd:?}"
    );
}

#[test]
fn arrival_by_range_or_box_fraction_brakes_to_a_stop() {
    let mut servo = Servo::new(ServoConfig::default()).unwrap();
    // 15 m high at 39 m: inside the 40 m arrival range.
    servo
        .observe(&[boat(330.0, 554.3 * 15.0 / 39.0)], (640, 480))
        .unwrap();
    let cmd = servo
        .step(
            Odometry {
                yaw_rate_rps: 0.0,
                surge_mps: 2.0,
            },
            0.05,
        )
        .unwrap();
    assert_eq!(cmd.state, TrackState::Arrived);
    assert_eq!(cmd.speed_cmd, 0.0);
    assert!(
        cmd.thrust.left_n < 0.0 && cmd.thrust.right_n < 0.0,
        "brakes: {cmd:?}"
    );
    let events = servo.take_events();
    assert!(
        matches!(events.last(), Some(ServoEvent::Arrived { range_estimate_m: Some(r), .. }) if (r - 39.0).abs() < 0.01)
    );
    let mut by_fraction = Servo::new(ServoConfig {
        arrival: Arrival::BoxFraction(0.5),
        ..ServoConfig::default()
    })
    .unwrap();
    by_fraction
        .observe(&[boat(320.0, 200.0)], (640, 480))
        .unwrap();
    assert_eq!(by_fraction.state(), TrackState::Tracking);
    by_fraction
        .observe(&[boat(320.0, 250.0)], (640, 480))
        .unwrap();
    assert_eq!(by_fraction.state(), TrackState::Arrived);
}

#[test]
fn lost_target_holds_then_searches_towards_its_side_then_stops() {
    let config = ServoConfig::default();
    let policy = config.lost.clone();
    let mut servo = Servo::new(config).unwrap();
    let dt = 0.05;
    // Seen on the right (box centre 500 px) for a second.
    for _ in 0..20 {
        servo.observe(&[boat(500.0, 40.0)], (640, 480)).unwrap();
        servo.step(STILL, dt).unwrap();
    }
    servo.take_events();
    servo.observe(&[], (640, 480)).unwrap();
    let mut states = Vec::new();
    let mut t = 0.0;
    while t < policy.hold_s + policy.search_s + 1.0 {
        let cmd = servo.step(STILL, dt).unwrap();
        states.push((t, cmd));
        t += dt;
    }
    let at = |s: f32| states.iter().find(|(t, _)| *t >= s).unwrap().1;
    let hold = at(policy.hold_s / 2.0);
    assert_eq!(hold.state, TrackState::Holding);
    assert_eq!(hold.yaw_rate_cmd, 0.0);
    let search = at(policy.hold_s + 1.0);
    assert_eq!(search.state, TrackState::Searching);
    assert!(
        search.yaw_rate_cmd < 0.0,
        "turns right, where it was last seen: {search:?}"
    );
    let stop = at(policy.hold_s + policy.search_s + 0.5);
    assert_eq!(stop.state, TrackState::Stopped);
    assert_eq!(stop.thrust, Thrust::default());
    let events = servo.take_events();
    assert!(matches!(events[0], ServoEvent::Lost { .. }), "{events:?}");
    assert!(matches!(
        events[1],
        ServoEvent::SearchStarted {
            towards_left: false,
            ..
        }
    ));
    assert!(matches!(events[2], ServoEvent::GaveUp { .. }));
    // It comes back: tracking again, with the outage reported.
    servo.observe(&[boat(300.0, 40.0)], (640, 480)).unwrap();
    assert_eq!(servo.state(), TrackState::Tracking);
    match &servo.take_events()[..] {
        [ServoEvent::Reacquired { after_s, .. }] => {
            assert!((*after_s as f32 - (policy.hold_s + policy.search_s + 1.0)).abs() < 0.2)
        }
        other => panic!("{other:?}"),
    }
    // Never seen at all: it gives up after the acquisition time.
    let mut blind = Servo::new(ServoConfig::default()).unwrap();
    let mut last = None;
    for _ in 0..((policy.acquire_s + 1.0) / dt) as usize {
        blind.observe(&[], (640, 480)).unwrap();
        last = Some(blind.step(STILL, dt).unwrap());
    }
    assert_eq!(last.unwrap().state, TrackState::Stopped);
    assert!(matches!(
        blind.take_events()[..],
        [ServoEvent::GaveUp { .. }]
    ));
}

#[test]
fn a_late_frame_acts_with_the_yaw_turned_since_its_capture() {
    // Two servos see the same frame: one at once, the other 0.5 s later, while the vessel
    // turns left at 0.1 rad/s. Given the capture time, the late one steers on the same
    // error as the prompt one; told nothing, it would steer on a stale bearing.
    let dt = 0.05;
    let turning = Odometry {
        yaw_rate_rps: 0.1,
        surge_mps: 0.0,
    };
    let frame = [boat(200.0, 40.0)];
    let mut prompt = Servo::new(ServoConfig::default()).unwrap();
    let mut late = prompt.clone();
    let mut naive = prompt.clone();
    for servo in [&mut prompt, &mut late, &mut naive] {
        servo.step(turning, dt).unwrap();
    }
    let captured = late.time_s();
    prompt.observe(&frame, (640, 480)).unwrap();
    for _ in 0..10 {
        for servo in [&mut prompt, &mut late, &mut naive] {
            servo.step(turning, dt).unwrap();
        }
    }
    late.observe_captured(&frame, (640, 480), captured).unwrap();
    naive.observe(&frame, (640, 480)).unwrap();
    let [p, l, n] = [&mut prompt, &mut late, &mut naive]
        .map(|s| s.step(turning, dt).unwrap().pixel_error_px.unwrap());
    assert!((p - l).abs() < 1e-3, "prompt {p} late {l}");
    // Half a second of turning at 0.1 rad/s moves a target 120 px left of centre by 28 px.
    assert!((n - p).abs() > 20.0, "prompt {p} naive {n}");
    // A capture in the future counts as now; before the kept history, as its oldest step.
    let mut future = naive.clone();
    future
        .observe_captured(&frame, (640, 480), future.time_s() + 5.0)
        .unwrap();
    let mut now = naive.clone();
    now.observe(&frame, (640, 480)).unwrap();
    assert_eq!(
        future.step(turning, dt).unwrap().pixel_error_px,
        now.step(turning, dt).unwrap().pixel_error_px
    );
    let err = naive
        .observe_captured(&frame, (640, 480), f64::NAN)
        .unwrap_err();
    assert!(err.to_string().contains("capture time"), "{err}");
}

#[test]
fn the_yaw_history_is_bounded() {
    let mut servo = Servo::new(ServoConfig::default()).unwrap();
    let turning = Odometry {
        yaw_rate_rps: 0.01,
        surge_mps: 0.0,
    };
    for _ in 0..(usv_vision::servo::YAW_HISTORY_STEPS + 100) {
        servo.step(turning, 0.01).unwrap();
    }
    // The first steps are forgotten: a capture at time 0 is carried from the oldest step
    // kept, so the turn it sees is the history's span, not the whole run's.
    let mut from_start = servo.clone();
    from_start
        .observe_captured(&[boat(320.0, 40.0)], (640, 480), 0.0)
        .unwrap();
    let error = from_start
        .step(STILL, 0.01)
        .unwrap()
        .pixel_error_px
        .unwrap();
    let span = 0.01 * 0.01 * (usv_vision::servo::YAW_HISTORY_STEPS as f32 - 1.0);
    let expected = -554.3 * span.tan();
    assert!((error - expected).abs() < 0.05, "{error} vs {expected}");
}

#[test]
fn a_cued_servo_acquires_only_the_vessel_at_the_cued_bearing_and_turns_towards_it() {
    let f = 554.3f32;
    // Cued 10 degrees right, within 5: the boat at 10 right is the target, not the more
    // confident one 25 degrees left.
    let column = |deg: f32| 320.0 + f * deg.to_radians().tan();
    let target = boat(column(10.0), 40.0);
    let mut other = boat(column(-25.0), 40.0);
    other.confidence = 0.95;
    let mut servo = Servo::new(ServoConfig::default()).unwrap();
    servo.cue((-10f32).to_radians(), 5f32.to_radians()).unwrap();
    // Before any frame, acquiring turns the bow right, towards the cue.
    let cmd = servo.step(STILL, 0.05).unwrap();
    assert_eq!(cmd.state, TrackState::Acquiring);
    assert!(cmd.yaw_rate_cmd < 0.0, "{cmd:?}");
    let obs = servo
        .observe(&[other.clone(), target.clone()], (640, 480))
        .unwrap();
    assert_eq!(obs.target, Some(target.clone()));
    // The other boat alone is never acquired.
    let mut alone = Servo::new(ServoConfig::default()).unwrap();
    alone.cue((-10f32).to_radians(), 5f32.to_radians()).unwrap();
    for _ in 0..100 {
        let obs = alone
            .observe(std::slice::from_ref(&other), (640, 480))
            .unwrap();
        assert_eq!(obs.target, None);
        alone.step(STILL, 0.05).unwrap();
    }
    // The window widens while the target stays unseen: after 20 s without it, 10 degrees
    // more at the default drift, a boat 18 degrees right is taken.
    let mut late = Servo::new(ServoConfig::default()).unwrap();
    late.cue((-10f32).to_radians(), 5f32.to_radians()).unwrap();
    let drifted = boat(column(18.0), 40.0);
    assert_eq!(
        late.observe(std::slice::from_ref(&drifted), (640, 480))
            .unwrap()
            .target,
        None
    );
    for _ in 0..400 {
        late.step(STILL, 0.05).unwrap();
    }
    assert_eq!(
        late.observe(std::slice::from_ref(&drifted), (640, 480))
            .unwrap()
            .target,
        Some(drifted)
    );
    // Bad cues are refused.
    assert!(servo.cue(f32::NAN, 0.1).is_err());
    assert!(servo.cue(0.1, 0.0).is_err());
    assert!(servo.cue(2.0, 0.1).is_err());
}

#[test]
fn the_track_gate_expects_the_box_to_grow_as_the_usv_closes_in() {
    // A 15 m vessel at 100 m: 83 px high. After running 30 m towards it unseen, it is
    // expected at 70 m (119 px): that box continues the track, one of the old size does not.
    let f = 554.3f32;
    let h = |range: f32| f * 15.0 / range;
    let run = |after: Detection| {
        let mut servo = Servo::new(ServoConfig::default()).unwrap();
        servo.observe(&[boat(320.0, h(100.0))], (640, 480)).unwrap();
        servo.step(STILL, 0.05).unwrap();
        servo.observe(&[], (640, 480)).unwrap();
        let ahead = Odometry {
            yaw_rate_rps: 0.0,
            surge_mps: 2.0,
        };
        for _ in 0..(15.0 / 0.05) as usize {
            servo.step(ahead, 0.05).unwrap();
        }
        assert_eq!(servo.state(), TrackState::Searching);
        servo.observe(&[after], (640, 480)).unwrap().target
    };
    let nearer = boat(320.0, h(70.0));
    assert_eq!(run(nearer.clone()), Some(nearer));
    assert_eq!(run(boat(320.0, h(100.0))), None);
}
