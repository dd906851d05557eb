//! What `vs-replay` plays and how it judges the live controller: the plan (which recorded
//! messages, from where, and when the recorded controller sent each command) and the
//! `--verify` comparison of live commands with recorded ones. Pure: the binary does the IPC
//! and the clock.

use std::collections::HashMap;

use ipc_types::PoseCommand;

use crate::{Entry, Recorded};

/// Where playback starts.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Start {
    /// At the frame the recorded controller's first command answered, with the newest robot
    /// state before it: what the controller had received before that frame did not
    /// influence it.
    Controller,
    /// At the first recorded message.
    Beginning,
}

/// What to play, and what the recorded controller did.
#[derive(Debug, Clone, Default)]
pub struct Plan {
    /// The FeatureFrames and RobotStates to play, in log-time order.
    pub play: Vec<Entry>,
    /// When the recorded controller sent each of its commands (log time, sorted), never before
    /// the frame it answers: before a message with a later log time, that many live commands
    /// must have been sent (causality).
    pub command_times: Vec<u64>,
    /// The recorded controller's session (its first command's or status's).
    pub session: Option<u64>,
    /// The recorded controller's commands, in the recorded order (`--verify`).
    pub commands: Vec<PoseCommand>,
}

impl Plan {
    pub fn new(entries: &[Entry], start: Start) -> Self {
        let session = entries.iter().find_map(|e| match e.msg {
            Recorded::Command(c) => Some(c.session_ns),
            Recorded::Status(s) => Some(s.session_ns),
            _ => None,
        });
        let ours = |e: &Entry| match e.msg {
            Recorded::Command(c) if Some(c.session_ns) == session => Some(c),
            _ => None,
        };
        // When each recorded command was sent: its stamp, but never before the frame it
        // answers (an earlier controller stamped a command with its wake-up time, which can
        // precede the frame read in that same wake-up; waiting for such a command before
        // playing its frame would deadlock). A camera restart repeats frame numbers: the
        // first one counts.
        let mut frames = HashMap::new();
        for e in entries {
            if let Recorded::Frame(f) = e.msg {
                frames.entry(f.frame_seq).or_insert(e.log_time);
            }
        }
        let mut command_times: Vec<u64> = entries
            .iter()
            .filter_map(|e| {
                let c = ours(e)?;
                let frame = frames.get(&c.frame_seq).filter(|_| c.frame_seq != 0);
                Some(frame.map_or(e.log_time, |&t| e.log_time.max(t.saturating_add(1))))
            })
            .collect();
        command_times.sort_unstable();
        let mut play: Vec<Entry> = entries
            .iter()
            .filter(|e| matches!(e.msg, Recorded::Frame(_) | Recorded::State(_)))
            .copied()
            .collect();
        // Stable: equal stamps keep the file order.
        play.sort_by_key(|e| e.log_time);
        let first_frame = entries
            .iter()
            .filter_map(ours)
            .find(|c| c.frame_seq != 0)
            .map(|c| c.frame_seq);
        let start_at = match (start, first_frame) {
            (Start::Controller, Some(seq)) => play
                .iter()
                .position(|e| matches!(e.msg, Recorded::Frame(f) if f.frame_seq == seq)),
            _ => None,
        };
        if let Some(at) = start_at {
            let state = play[..at]
                .iter()
                .rposition(|e| matches!(e.msg, Recorded::State(_)));
            play = play
                .iter()
                .enumerate()
                .filter(|(i, _)| *i >= at || Some(*i) == state)
                .map(|(_, e)| *e)
                .collect();
        }
        Self {
            play,
            command_times,
            session,
            commands: entries.iter().filter_map(ours).collect(),
        }
    }

    /// How many commands the recorded controller had sent before a message logged at
    /// `log_time`.
    pub fn commands_due(&self, log_time: u64) -> usize {
        self.command_times.partition_point(|&t| t < log_time)
    }
}

/// What of a command a replay must reproduce: the increment, k, lambda, hold (not the stamps,
/// which are this run's).
fn bits(c: &PoseCommand) -> ([u64; 3], [u64; 3], u64, u64, u8) {
    (
        c.translation_m.map(f64::to_bits),
        c.rotation_rad.map(f64::to_bits),
        c.k.to_bits(),
        c.lambda.to_bits(),
        c.hold,
    )
}

/// `--verify`: the live controller's commands differ from the recorded ones.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum Divergence {
    #[error(
        "the live controller's command {index} differs from the recorded one: \
         recorded {recorded:?}, live {live:?}"
    )]
    Differs {
        index: usize,
        recorded: Box<PoseCommand>,
        live: Box<PoseCommand>,
    },
    #[error("the live controller sent {live} commands, the recording has {recorded}")]
    Count { live: usize, recorded: usize },
}

/// Compares each live command, in order, with the recorded one of the same index.
#[derive(Debug, Clone)]
pub struct Verifier<'a> {
    recorded: &'a [PoseCommand],
    live: usize,
    first: Option<Divergence>,
}

impl<'a> Verifier<'a> {
    pub fn new(recorded: &'a [PoseCommand]) -> Self {
        Self {
            recorded,
            live: 0,
            first: None,
        }
    }

    /// The next live command.
    pub fn on_live(&mut self, c: &PoseCommand) {
        let n = self.live;
        if self.first.is_none() && self.recorded.get(n).is_none_or(|r| bits(r) != bits(c)) {
            self.first = Some(Divergence::Differs {
                index: n,
                recorded: Box::new(self.recorded.get(n).copied().unwrap_or_default()),
                live: Box::new(*c),
            });
        }
        self.live += 1;
    }

    /// Live commands seen.
    pub fn live(&self) -> usize {
        self.live
    }

    /// The first difference, else a different count, else identical.
    pub fn verdict(&self) -> Result<(), Divergence> {
        if let Some(d) = &self.first {
            return Err(d.clone());
        }
        if self.live != self.recorded.len() {
            return Err(Divergence::Count {
                live: self.live,
                recorded: self.recorded.len(),
            });
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use ipc_types::{FeatureFrame, RobotState};

    fn frame(t: u64, seq: u64) -> Entry {
        Entry {
            log_time: t,
            msg: Recorded::Frame(FeatureFrame {
                frame_seq: seq,
                ..FeatureFrame::default()
            }),
        }
    }
    fn state(t: u64) -> Entry {
        Entry {
            log_time: t,
            msg: Recorded::State(RobotState::default()),
        }
    }
    fn command(t: u64, frame_seq: u64, x: f64) -> Entry {
        Entry {
            log_time: t,
            msg: Recorded::Command(PoseCommand {
                session_ns: 7,
                frame_seq,
                translation_m: [x, 0.0, 0.0],
                ..PoseCommand::default()
            }),
        }
    }

    fn log_times(p: &Plan) -> Vec<u64> {
        p.play.iter().map(|e| e.log_time).collect()
    }

    #[test]
    fn playback_starts_at_the_first_answered_frame_with_the_state_before_it() {
        let entries = [
            state(10),
            frame(20, 1),
            state(30),
            frame(40, 2),
            command(45, 2, 0.1),
            frame(60, 3),
            command(65, 3, 0.2),
        ];
        let p = Plan::new(&entries, Start::Controller);
        assert_eq!(log_times(&p), [30, 40, 60]);
        assert_eq!(p.session, Some(7));
        assert_eq!(p.commands.len(), 2);
        assert_eq!(log_times(&Plan::new(&entries, Start::Beginning)).len(), 5);
        // Frame 3 may be played only after the first command was sent live.
        assert_eq!(p.commands_due(40), 0);
        assert_eq!(p.commands_due(60), 1);
    }

    #[test]
    fn a_command_stamped_before_its_frame_counts_after_it() {
        // Stamped with the wake-up time (35), before the frame it answers (40).
        let entries = [frame(40, 2), command(35, 2, 0.1)];
        let p = Plan::new(&entries, Start::Beginning);
        assert_eq!(p.command_times, [41]);
        assert_eq!(p.commands_due(40), 0);
    }

    #[test]
    fn the_verifier_names_the_first_difference_and_a_missing_command() {
        let entries = [command(1, 1, 0.1), command(2, 2, 0.2)];
        let p = Plan::new(&entries, Start::Beginning);
        let cmd = |e: &Entry| match e.msg {
            Recorded::Command(c) => c,
            _ => unreachable!(),
        };
        let mut v = Verifier::new(&p.commands);
        v.on_live(&cmd(&entries[0]));
        v.on_live(&cmd(&entries[1]));
        assert_eq!(v.verdict(), Ok(()));

        let mut v = Verifier::new(&p.commands);
        v.on_live(&cmd(&entries[0]));
        assert_eq!(
            v.verdict(),
            Err(Divergence::Count {
                live: 1,
                recorded: 2
            })
        );

        let mut v = Verifier::new(&p.commands);
        let mut off = cmd(&entries[1]);
        off.translation_m[0] = f64::from_bits(off.translation_m[0].to_bits() + 1);
        v.on_live(&cmd(&entries[0]));
        v.on_live(&off);
        assert!(matches!(
            v.verdict(),
            Err(Divergence::Differs { index: 1, .. })
        ));
    }
}
