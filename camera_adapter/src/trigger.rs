//! When the camera daemon takes a frame (`[trigger]` of camera.toml), decided with the time
//! passed in: in `rate` mode on every tick of the frame clock; in `settled` mode once per robot
//! command, as soon as the robot is at rest after it, and otherwise every `keepalive_ms` so the
//! controller can tell a live camera from a dead one.

use std::time::Duration;

use ipc_types::RobotState;

use crate::config::TriggerMode;

#[derive(Debug, Clone)]
pub struct Trigger {
    mode: TriggerMode,
    keepalive_ns: u64,
    /// (controller session, command seq) the last settled frame was taken for.
    triggered_for: Option<(u64, u64)>,
}

impl Trigger {
    pub fn new(mode: TriggerMode, keepalive_ns: u64) -> Self {
        Self {
            mode,
            keepalive_ns,
            triggered_for: None,
        }
    }

    /// The frame clock's period: the configured rate, or the pace of a replayed source
    /// (`source_period`, files and video), in `rate` mode; a quarter of the keep-alive period
    /// in `settled` mode (often enough to keep it).
    pub fn tick_period(&self, frame_period: Duration, source_period: Option<Duration>) -> Duration {
        match self.mode {
            TriggerMode::Rate => source_period.unwrap_or(frame_period),
            TriggerMode::Settled => Duration::from_nanos(self.keepalive_ns / 4),
        }
    }

    /// Whether the frame clock is the daemon's periodic input (for the spin window).
    pub fn clocked(&self) -> bool {
        self.mode == TriggerMode::Rate
    }

    /// Whether to take a frame now: `tick` is whether the frame clock fired since the last
    /// call, `latest` the newest RobotState, `last_frame_ns` when the last frame was taken.
    pub fn due(
        &mut self,
        tick: bool,
        latest: Option<&RobotState>,
        now_ns: u64,
        last_frame_ns: u64,
    ) -> bool {
        match self.mode {
            TriggerMode::Rate => tick,
            TriggerMode::Settled => {
                let settled_on = latest
                    .filter(|st| st.at_rest())
                    .map(|st| (st.command_session_ns, st.last_command_seq));
                if settled_on.is_some() && settled_on != self.triggered_for {
                    self.triggered_for = settled_on;
                    true
                } else {
                    tick && now_ns.saturating_sub(last_frame_ns) >= self.keepalive_ns
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use ipc_types::MotionState;

    use super::*;

    fn state(motion: MotionState, seq: u64) -> RobotState {
        RobotState {
            motion_state: motion as u8,
            command_session_ns: 7,
            last_command_seq: seq,
            ..RobotState::default()
        }
    }

    #[test]
    fn rate_mode_follows_the_clock() {
        let mut t = Trigger::new(TriggerMode::Rate, 250_000_000);
        let p = Duration::from_millis(71);
        assert_eq!(t.tick_period(p, None), p);
        assert_eq!(
            t.tick_period(p, Some(Duration::from_millis(40)))
                .as_millis(),
            40
        );
        assert!(t.clocked());
        assert!(t.due(true, None, 0, 0));
        assert!(!t.due(false, Some(&state(MotionState::Settled, 1)), 0, 0));
    }

    #[test]
    fn settled_mode_takes_one_frame_per_command_and_keeps_alive() {
        let ms = 1_000_000;
        let mut t = Trigger::new(TriggerMode::Settled, 250 * ms);
        assert!(!t.clocked());
        assert_eq!(
            t.tick_period(Duration::from_millis(71), None).as_millis(),
            62
        );
        let moving = state(MotionState::Moving, 1);
        let settled = state(MotionState::Settled, 1);
        assert!(!t.due(false, Some(&moving), 10 * ms, 0));
        assert!(
            t.due(false, Some(&settled), 20 * ms, 0),
            "settled after command 1"
        );
        assert!(
            !t.due(false, Some(&settled), 30 * ms, 20 * ms),
            "once per command"
        );
        assert!(
            !t.due(true, Some(&settled), 100 * ms, 20 * ms),
            "keep-alive not due yet"
        );
        assert!(t.due(true, Some(&settled), 270 * ms, 20 * ms), "keep-alive");
        assert!(
            !t.due(false, Some(&settled), 280 * ms, 270 * ms),
            "only on a tick"
        );
        assert!(t.due(
            false,
            Some(&state(MotionState::Holding, 2)),
            290 * ms,
            270 * ms
        ));
    }
}
