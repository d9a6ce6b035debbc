//! A PID controller for real loops: derivative on the measurement (no kick when the setpoint
//! jumps) through a first-order low-pass, conditional integration plus an integral clamp
//! against wind-up, output limits and an output rate limit.

use crate::error::{Error, Result};

/// PID gains and limits.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct PidConfig {
    /// Proportional gain (>= 0).
    pub kp: f32,
    /// Integral gain per second (>= 0).
    pub ki: f32,
    /// Derivative gain in seconds (>= 0).
    pub kd: f32,
    /// Output range `[min, max]`.
    pub output_limits: [f32; 2],
    /// Largest change of the output per second; `None` for no limit.
    pub rate_limit: Option<f32>,
    /// Largest magnitude of `ki * integral`; `None` leaves only the output limits.
    pub integral_limit: Option<f32>,
    /// Time constant of the derivative's low-pass filter, seconds (0 for none).
    pub derivative_tau_s: f32,
}

impl PidConfig {
    /// A PID with these gains, output limits `[-limit, limit]`, no rate limit, and a
    /// derivative filter of 0.1 s.
    pub fn new(kp: f32, ki: f32, kd: f32, limit: f32) -> Self {
        PidConfig {
            kp,
            ki,
            kd,
            output_limits: [-limit, limit],
            rate_limit: None,
            integral_limit: None,
            derivative_tau_s: 0.1,
        }
    }

    /// Checks that the gains and limits make a controller.
    pub fn validate(&self) -> Result<()> {
        let [lo, hi] = self.output_limits;
        let gains_ok = [self.kp, self.ki, self.kd]
            .iter()
            .all(|g| g.is_finite() && *g >= 0.0);
        let limits_ok = !lo.is_nan() && !hi.is_nan() && lo < hi;
        let positive = |v: Option<f32>| v.is_none_or(|v| v > 0.0 && !v.is_nan());
        let tau_ok = self.derivative_tau_s.is_finite() && self.derivative_tau_s >= 0.0;
        if gains_ok
            && limits_ok
            && positive(self.rate_limit)
            && positive(self.integral_limit)
            && tau_ok
        {
            Ok(())
        } else {
            Err(Error::InvalidConfig(format!(
                "PID {self:?}: gains must be finite and >= 0, limits ordered, rate and integral limits > 0, tau >= 0"
            )))
        }
    }
}

/// The controller and its state.
#[derive(Debug, Clone)]
pub struct Pid {
    config: PidConfig,
    integral: f32,
    last_measurement: Option<f32>,
    derivative: f32,
    last_output: Option<f32>,
}

/// Refuses a time step that would make the controller produce NaN or infinities.
pub(crate) fn check_dt(dt: f32) -> Result<()> {
    if dt.is_finite() && dt > 0.0 {
        Ok(())
    } else {
        Err(Error::BadTimeStep(dt))
    }
}

/// Refuses a non-finite input, naming it.
pub(crate) fn check_finite(what: &str, v: f32) -> Result<()> {
    if v.is_finite() {
        Ok(())
    } else {
        Err(Error::InvalidInput(format!(
            "{what} is {v}, not a finite number"
        )))
    }
}

impl Pid {
    /// A controller at rest.
    pub fn new(config: PidConfig) -> Result<Self> {
        config.validate()?;
        Ok(Pid {
            config,
            integral: 0.0,
            last_measurement: None,
            derivative: 0.0,
            last_output: None,
        })
    }

    /// Its settings.
    pub fn config(&self) -> &PidConfig {
        &self.config
    }

    /// The integral term `ki * integral` it currently carries.
    pub fn integral_term(&self) -> f32 {
        self.config.ki * self.integral
    }

    /// Forgets all history: integral, derivative and the last output.
    pub fn reset(&mut self) {
        self.integral = 0.0;
        self.last_measurement = None;
        self.derivative = 0.0;
        self.last_output = None;
    }

    /// One update: the output for `setpoint - measurement` after `dt` seconds.
    pub fn update(&mut self, setpoint: f32, measurement: f32, dt: f32) -> Result<f32> {
        check_dt(dt)?;
        check_finite("PID setpoint", setpoint)?;
        check_finite("PID measurement", measurement)?;
        let c = &self.config;
        let error = setpoint - measurement;
        if !error.is_finite() {
            return Err(Error::InvalidInput(format!(
                "PID error {setpoint} - {measurement} overflows"
            )));
        }
        // Derivative of -measurement, low-passed.
        if let Some(last) = self.last_measurement {
            let raw = -(measurement - last) / dt;
            let alpha = dt / (c.derivative_tau_s + dt);
            self.derivative += alpha * (raw.clamp(-1e12, 1e12) - self.derivative);
        }
        self.last_measurement = Some(measurement);
        let [lo, hi] = c.output_limits;
        let p_d = c.kp * error + c.kd * self.derivative;
        // Conditional integration: only while it does not push a saturated output further.
        if c.ki > 0.0 {
            let candidate = self.integral + error * dt;
            let unclamped = p_d + c.ki * candidate;
            let winding = (unclamped > hi && error > 0.0) || (unclamped < lo && error < 0.0);
            if !winding {
                self.integral = candidate;
            }
            if let Some(limit) = c.integral_limit {
                self.integral = self.integral.clamp(-limit / c.ki, limit / c.ki);
            }
        }
        let mut out = (p_d + c.ki * self.integral).clamp(lo, hi);
        if let (Some(rate), Some(last)) = (c.rate_limit, self.last_output) {
            let step = rate * dt;
            out = out.clamp(last - step, last + step);
        }
        // Large but finite gains can still overflow: never hand out a non-finite command.
        if !out.is_finite() {
            out = if error >= 0.0 { hi } else { lo }.clamp(lo, hi);
            if !out.is_finite() {
                out = 0f32.clamp(lo, hi);
            }
        }
        self.last_output = Some(out);
        Ok(out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn proportional_only_is_the_gain_times_the_error() {
        let mut pid = Pid::new(PidConfig::new(2.0, 0.0, 0.0, 100.0)).unwrap();
        assert_eq!(pid.update(3.0, 1.0, 0.1).unwrap(), 4.0);
    }

    #[test]
    fn bad_time_steps_are_errors() {
        let mut pid = Pid::new(PidConfig::new(1.0, 1.0, 1.0, 1.0)).unwrap();
        for dt in [0.0, -0.1, f32::NAN, f32::INFINITY] {
            assert!(matches!(
                pid.update(1.0, 0.0, dt),
                Err(Error::BadTimeStep(_))
            ));
        }
        assert!(pid.update(f32::NAN, 0.0, 0.1).is_err());
        assert!(pid.update(0.0, f32::NEG_INFINITY, 0.1).is_err());
    }
}
