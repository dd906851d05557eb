//! The URScript control program the driver sends over the secondary interface (TCP 30002) at
//! activation, and the register layout it shares with the driver (and the fake controller,
//! which executes the same protocol without a URScript interpreter).
//!
//! Inputs (the driver's RTDE input recipe, [`INPUTS`]):
//! - `input_int_register_0`: command id; a new value is a new command.
//! - `input_int_register_1`: its kind, [`KIND_MOVE`] or [`KIND_HOLD`].
//! - `input_int_register_2`: the session token; the program echoes it once in
//!   `output_int_register_2` when it starts, so the driver knows its own program runs (not an
//!   older one).
//! - `input_double_register_0..5`: the increment `p[x, y, z, rx, ry, rz]` in the tool frame (m,
//!   rotation vector in rad).
//! - `input_double_register_6`: the motion time (s) at the configured speeds.
//!
//! Outputs (in the driver's output recipe, [`OUTPUTS`]): `output_int_register_0` the id of the
//! last command taken (the acknowledgement), `output_int_register_1` the id of the last command
//! finished (a move that reached its target, a hold that stopped), `output_int_register_2` the
//! token.
//!
//! A move is `movel(pose_trans(get_actual_tcp_pose(), p[...]), a, v, t)` in a thread, so that a
//! newer command can replace it: the main loop kills the thread and stops (`stopl` at the
//! configured deceleration) before it starts the next move. A hold is that stop alone.

use std::fmt::Write as _;

/// The first line of every program vservo sends (the fake checks it).
pub const PROGRAM_HEADER: &str = "def vservo_control():";
/// The program's protocol version, in its second line.
pub const PROGRAM_MARKER: &str = "# vservo-ur-program 1";
/// The program that stops the control program (sent by `deactivate`).
pub const STOP_HEADER: &str = "def vservo_stop():";

pub const KIND_MOVE: i32 = 1;
pub const KIND_HOLD: i32 = 2;

/// The output recipe, in this order ([`Sample`](super::driver::Sample) reads it by index). The
/// last two read back the command id and token registers as the controller holds them: the
/// program reads them once when it starts, so the driver sends it only once they hold this
/// session's values (an input write and a program upload travel on different connections).
pub const OUTPUTS: [&str; 11] = [
    "timestamp",
    "actual_TCP_pose",
    "actual_q",
    "robot_mode",
    "safety_mode",
    "runtime_state",
    "output_int_register_0",
    "output_int_register_1",
    "output_int_register_2",
    "input_int_register_0",
    "input_int_register_2",
];

/// The input recipe, in this order.
pub const INPUTS: [&str; 10] = [
    "input_int_register_0",
    "input_int_register_1",
    "input_int_register_2",
    "input_double_register_0",
    "input_double_register_1",
    "input_double_register_2",
    "input_double_register_3",
    "input_double_register_4",
    "input_double_register_5",
    "input_double_register_6",
];

/// The control program: `acceleration_m_s2` for `movel`, `deceleration_m_s2` for `stopl`,
/// `speed_m_s` the `movel` speed (the time register decides the duration).
pub fn control_program(acceleration_m_s2: f64, deceleration_m_s2: f64, speed_m_s: f64) -> String {
    let mut s = String::new();
    let a = acceleration_m_s2;
    let d = deceleration_m_s2;
    let v = speed_m_s;
    // `{:?}` prints f64 with a decimal point, which URScript needs for a float literal.
    let _ = write!(
        s,
        "{PROGRAM_HEADER}
  {PROGRAM_MARKER} (robot_adapter::ur::program)
  global mv_target = get_actual_tcp_pose()
  global mv_time = 0.0
  global mv_id = 0
  global mv_busy = False
  thread mover():
    movel(mv_target, a={a:?}, v={v:?}, t=mv_time)
    write_output_integer_register(1, mv_id)
    mv_busy = False
  end
  last = read_input_integer_register(0)
  write_output_integer_register(0, last)
  write_output_integer_register(1, last)
  write_output_integer_register(2, read_input_integer_register(2))
  th = 0
  while True:
    id = read_input_integer_register(0)
    if id != last:
      last = id
      kind = read_input_integer_register(1)
      if mv_busy:
        kill th
        mv_busy = False
      end
      stopl({d:?})
      if kind == {KIND_MOVE}:
        inc = p[read_input_float_register(0), read_input_float_register(1), read_input_float_register(2), read_input_float_register(3), read_input_float_register(4), read_input_float_register(5)]
        mv_target = pose_trans(get_actual_tcp_pose(), inc)
        mv_time = read_input_float_register(6)
        mv_id = id
        mv_busy = True
        write_output_integer_register(0, id)
        th = run mover()
      else:
        write_output_integer_register(0, id)
        write_output_integer_register(1, id)
      end
    end
    sync()
  end
end
"
    );
    s
}

/// The program that replaces the control program and stops the arm.
pub fn stop_program(deceleration_m_s2: f64) -> String {
    format!("{STOP_HEADER}\n  stopl({deceleration_m_s2:?})\nend\n")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_program_reads_the_registers_of_the_input_recipe_and_writes_the_outputs() {
        let p = control_program(0.5, 1.2, 0.25);
        assert!(p.starts_with(PROGRAM_HEADER), "{p}");
        assert!(p.lines().nth(1).unwrap().trim().starts_with(PROGRAM_MARKER));
        assert!(p.ends_with("end\n"));
        for i in 0..3 {
            assert!(
                p.contains(&format!("read_input_integer_register({i})")),
                "{i}"
            );
            assert!(
                p.contains(&format!("write_output_integer_register({i},")),
                "{i}"
            );
            assert!(OUTPUTS.contains(&format!("output_int_register_{i}").as_str()));
            assert!(INPUTS.contains(&format!("input_int_register_{i}").as_str()));
        }
        for i in 0..7 {
            assert!(
                p.contains(&format!("read_input_float_register({i})")),
                "{i}"
            );
            assert!(INPUTS.contains(&format!("input_double_register_{i}").as_str()));
        }
        assert!(
            p.contains("stopl(1.2)") && p.contains("a=0.5, v=0.25"),
            "{p}"
        );
        assert!(p.contains("pose_trans(get_actual_tcp_pose(), inc)"));
        // Every block opened is closed (URScript's `end`).
        let opens = p
            .lines()
            .filter(|l| {
                let t = l.trim();
                t.starts_with("def ")
                    || t.starts_with("thread ")
                    || t.starts_with("if ")
                    || t.starts_with("while ")
            })
            .count();
        let ends = p.lines().filter(|l| l.trim() == "end").count();
        assert_eq!(opens, ends, "{p}");
        assert_eq!(stop_program(1.0), "def vservo_stop():\n  stopl(1.0)\nend\n");
    }
}
