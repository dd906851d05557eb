//! A simulated robot: executes end-effector increments as constant-velocity screw motions over a
//! fixed motion time, with optional execution noise, and reports the interpolated pose.
//!
//! For tests of what uses a driver, [`SimDriver::inject_fault`] stands in for a robot alarm:
//! the motion stops, `read_state` reports `Fault` and `command` returns `Fault` without
//! moving, until [`RobotDriver::reset`] (as the hses driver's latched faults).

use ipc_types::MotionState;
use nalgebra::{Isometry3, Vector3};
use rand::SeedableRng;
use rand::rngs::StdRng;
use rand_distr::{Distribution, Normal};
use servo::Increment;

use crate::driver::{DriverError, DriverState, FaultLatch, Lifecycle, RobotDriver};

/// Sim settings (SI units).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SimConfig {
    /// End-effector pose in the base frame at start.
    pub initial_pose: Isometry3<f64>,
    /// How long every commanded motion takes.
    pub motion_time_ns: u64,
    /// Standard deviation of the execution error per axis (m, rad), applied at the end of
    /// each motion in the end-effector frame.
    pub noise_translation_m: f64,
    pub noise_rotation_rad: f64,
    pub seed: u64,
}

#[derive(Debug, Clone, Copy)]
struct Motion {
    start: Isometry3<f64>,
    /// The whole motion as a twist; the pose at fraction `s` is `start · exp(s · twist)`.
    twist: Increment,
    t0_ns: u64,
}

/// The simulated robot.
#[derive(Debug)]
pub struct SimDriver {
    config: SimConfig,
    lifecycle: Lifecycle,
    pose: Isometry3<f64>,
    motion: Option<Motion>,
    holding: bool,
    settled_ns: u64,
    /// An injected fault, latched until `reset`.
    fault: FaultLatch,
    rng: StdRng,
    noise_t: Option<Normal<f64>>,
    noise_r: Option<Normal<f64>>,
}

impl SimDriver {
    pub fn new(config: SimConfig) -> Self {
        let normal = |s: f64| {
            if s > 0.0 {
                Normal::new(0.0, s).ok()
            } else {
                None
            }
        };
        Self {
            lifecycle: Lifecycle::Unconfigured,
            pose: config.initial_pose,
            motion: None,
            holding: false,
            settled_ns: 0,
            fault: FaultLatch::new("sim"),
            rng: StdRng::seed_from_u64(config.seed),
            noise_t: normal(config.noise_translation_m),
            noise_r: normal(config.noise_rotation_rad),
            config,
        }
    }

    /// Latches a fault at `now_ns`, as a robot alarm would: the motion stops where it is,
    /// `read_state` reports `Fault`, `command` fails with `Fault`, until `reset`.
    pub fn inject_fault(&mut self, message: impl Into<String>, now_ns: u64) {
        self.advance(now_ns);
        if self.motion.take().is_some() {
            self.settled_ns = now_ns.max(1);
        }
        self.fault.latch(message.into());
    }

    /// The latched fault, if any.
    pub fn fault(&self) -> Option<&str> {
        self.fault.cause()
    }

    /// Advances the interpolation to `now_ns`.
    fn advance(&mut self, now_ns: u64) {
        let Some(m) = self.motion else { return };
        let elapsed = now_ns.saturating_sub(m.t0_ns);
        let duration = self.config.motion_time_ns.max(1);
        if elapsed >= duration {
            self.pose = m.start * m.twist.exp();
            self.motion = None;
            self.settled_ns = now_ns.max(1);
        } else {
            // Lossless enough: both are below 2^53 ns for any sane motion time.
            let s = elapsed as f64 / duration as f64;
            self.pose = m.start * m.twist.scaled(s).exp();
        }
    }

    fn noise(&mut self) -> Increment {
        let mut v = |n: Option<Normal<f64>>| {
            let mut out = Vector3::zeros();
            if let Some(n) = n {
                for c in out.iter_mut() {
                    *c = n.sample(&mut self.rng);
                }
            }
            out
        };
        let t = v(self.noise_t);
        let r = v(self.noise_r);
        Increment::new(t, r)
    }

    fn require_active(&self, call: &'static str) -> Result<(), DriverError> {
        self.lifecycle.require(Lifecycle::Active, call)
    }
}

impl RobotDriver for SimDriver {
    fn name(&self) -> &'static str {
        "sim"
    }

    fn lifecycle(&self) -> Lifecycle {
        self.lifecycle
    }

    fn configure(&mut self) -> Result<(), DriverError> {
        self.lifecycle
            .advance("configure", Lifecycle::Unconfigured, Lifecycle::Inactive)
    }

    fn activate(&mut self) -> Result<(), DriverError> {
        self.lifecycle
            .advance("activate", Lifecycle::Inactive, Lifecycle::Active)
    }

    fn command(&mut self, motion: &Isometry3<f64>, now_ns: u64) -> Result<(), DriverError> {
        self.require_active("command")?;
        self.fault.refuse("command")?;
        let twist = Increment::log(motion);
        if !twist.is_finite() {
            return Err(DriverError::Refused("non-finite motion".into()));
        }
        self.advance(now_ns);
        let target = self.pose * motion * self.noise().exp();
        let twist = Increment::log(&(self.pose.inverse() * target));
        self.motion = Some(Motion {
            start: self.pose,
            twist,
            t0_ns: now_ns,
        });
        self.holding = false;
        self.settled_ns = 0;
        Ok(())
    }

    fn hold(&mut self, now_ns: u64) -> Result<(), DriverError> {
        self.require_active("hold")?;
        self.advance(now_ns);
        if self.motion.take().is_some() || self.settled_ns == 0 {
            self.settled_ns = now_ns.max(1);
        }
        self.holding = true;
        Ok(())
    }

    fn read_state(&mut self, now_ns: u64) -> Result<DriverState, DriverError> {
        self.lifecycle.require_configured("read_state")?;
        self.advance(now_ns);
        let motion = if self.fault.is_latched() {
            MotionState::Fault
        } else if self.motion.is_some() {
            MotionState::Moving
        } else if self.holding {
            MotionState::Holding
        } else {
            MotionState::Settled
        };
        Ok(DriverState {
            pose: self.pose,
            motion,
            settled_ns: self.settled_ns,
        })
    }

    fn deactivate(&mut self) -> Result<(), DriverError> {
        self.require_active("deactivate")?;
        self.motion = None;
        self.lifecycle = Lifecycle::Inactive;
        Ok(())
    }

    /// The sim has no alarm of its own: this clears an injected fault, nothing else.
    fn reset(&mut self, _now_ns: u64) -> Result<(), DriverError> {
        self.lifecycle.require_configured("reset")?;
        self.fault.clear();
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sim() -> SimDriver {
        let mut d = SimDriver::new(SimConfig {
            initial_pose: Isometry3::identity(),
            motion_time_ns: 100,
            noise_translation_m: 0.0,
            noise_rotation_rad: 0.0,
            seed: 1,
        });
        d.configure().unwrap();
        d.activate().unwrap();
        d
    }

    #[test]
    fn lifecycle_is_enforced() {
        let mut d = SimDriver::new(SimConfig {
            initial_pose: Isometry3::identity(),
            motion_time_ns: 1,
            noise_translation_m: 0.0,
            noise_rotation_rad: 0.0,
            seed: 1,
        });
        assert!(d.command(&Isometry3::identity(), 0).is_err());
        assert!(d.activate().is_err());
        d.configure().unwrap();
        d.activate().unwrap();
        d.deactivate().unwrap();
        assert!(matches!(d.hold(0), Err(DriverError::WrongState { .. })));
    }

    #[test]
    fn a_motion_is_interpolated_and_ends_at_its_target() {
        let mut d = sim();
        let m = Increment::new(Vector3::new(0.1, 0.0, 0.0), Vector3::new(0.0, 0.0, 0.2)).exp();
        d.command(&m, 1000).unwrap();
        let mid = d.read_state(1050).unwrap();
        assert_eq!(mid.motion, MotionState::Moving);
        let end = d.read_state(1100).unwrap();
        assert_eq!(end.motion, MotionState::Settled);
        assert!((end.pose.translation.vector - m.translation.vector).norm() < 1e-12);
        assert!(end.pose.rotation.angle_to(&m.rotation) < 1e-12);
        assert_eq!(end.settled_ns, 1100);
    }

    #[test]
    fn an_injected_fault_blocks_commands_until_reset_also_through_a_box() {
        let mut d: Box<dyn RobotDriver> = Box::new(sim());
        let m = Increment::new(Vector3::new(0.1, 0.0, 0.0), Vector3::zeros()).exp();
        assert_eq!(d.reset(0), Ok(()), "nothing to reset is fine");
        d.command(&m, 0).unwrap();
        let mut s = sim();
        s.command(&m, 0).unwrap();
        s.inject_fault("injected", 50);
        assert_eq!(s.read_state(60).unwrap().motion, MotionState::Fault);
        assert!(matches!(s.command(&m, 60), Err(DriverError::Fault(_))));
        let st = s.read_state(500).unwrap();
        assert!(
            (st.pose.translation.vector.x - 0.05).abs() < 1e-12,
            "stopped"
        );
        assert!(s.hold(70).is_ok(), "a hold is always obeyed");
        let mut boxed: Box<dyn RobotDriver> = Box::new(s);
        boxed.reset(80).unwrap();
        assert_eq!(boxed.read_state(90).unwrap().motion, MotionState::Holding);
        boxed.command(&m, 100).unwrap();
        assert_eq!(boxed.read_state(150).unwrap().motion, MotionState::Moving);
    }

    #[test]
    fn the_default_reset_refuses() {
        struct NoReset(SimDriver);
        impl RobotDriver for NoReset {
            fn name(&self) -> &'static str {
                "noreset"
            }
            fn lifecycle(&self) -> Lifecycle {
                self.0.lifecycle()
            }
            fn configure(&mut self) -> Result<(), DriverError> {
                self.0.configure()
            }
            fn activate(&mut self) -> Result<(), DriverError> {
                self.0.activate()
            }
            fn command(&mut self, m: &Isometry3<f64>, t: u64) -> Result<(), DriverError> {
                self.0.command(m, t)
            }
            fn hold(&mut self, t: u64) -> Result<(), DriverError> {
                self.0.hold(t)
            }
            fn read_state(&mut self, t: u64) -> Result<DriverState, DriverError> {
                self.0.read_state(t)
            }
            fn deactivate(&mut self) -> Result<(), DriverError> {
                self.0.deactivate()
            }
        }
        let mut d: Box<dyn RobotDriver> = Box::new(NoReset(sim()));
        assert!(matches!(d.reset(0), Err(DriverError::Refused(_))));
    }

    #[test]
    fn hold_stops_mid_motion() {
        let mut d = sim();
        let m = Increment::new(Vector3::new(0.1, 0.0, 0.0), Vector3::zeros()).exp();
        d.command(&m, 0).unwrap();
        d.hold(50).unwrap();
        let s = d.read_state(500).unwrap();
        assert_eq!(s.motion, MotionState::Holding);
        assert!((s.pose.translation.vector.x - 0.05).abs() < 1e-12);
    }
}
