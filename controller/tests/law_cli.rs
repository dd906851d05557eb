//! `vs-controller law`: JSON in, JSON out; bad input → exit 2, one line on stderr, no stdout.
#![allow(clippy::unwrap_used, clippy::expect_used)] // a panic is a test's failure report

use std::io::Write;
use std::process::{Command, Stdio};

use controller::law_reply::LawReply;

fn law(request: &str) -> (i32, String, String) {
    let mut child = Command::new(env!("CARGO_BIN_EXE_vs-controller"))
        .arg("law")
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    child
        .stdin
        .take()
        .unwrap()
        .write_all(request.as_bytes())
        .unwrap();
    let out = child.wait_with_output().unwrap();
    (
        out.status.code().unwrap_or(-1),
        String::from_utf8(out.stdout).unwrap(),
        String::from_utf8(out.stderr).unwrap(),
    )
}

const FEATURES: &str = r#""features": [[-0.30,-0.15],[0.35,-0.20],[0.30,0.25],[-0.36,0.20]],
  "desired": [[-0.3442,-0.1831],[0.3331,-0.1916],[0.3359,0.2154],[-0.3356,0.2335]],
  "depths": [0.6,0.6,0.6,0.6]"#;

#[test]
fn prints_the_monitored_command() {
    let req = format!(
        r#"{{"law": "rotational-compensation", "translation_term": "full", "interaction": "current",
        "lambda": 0.6, "monitor": {{"max_translation_step_mm": 200, "max_rotation_step_deg": 5,
        "norm": "per-axis"}}, {FEATURES}}}"#
    );
    let (code, out, err) = law(&req);
    assert_eq!(code, 0, "{err}");
    let v: LawReply = serde_json::from_str(&out).unwrap();
    assert!(v.k > 1.0, "the 5° limit binds on this input");
    assert!((v.lambda_used - 0.6 / v.k).abs() < 1e-12);
    let max = v.rotation_rad.iter().fold(0.0f64, |m, x| m.max(x.abs()));
    assert!((max - 5f64.to_radians()).abs() < 1e-12 || max < 5f64.to_radians());
}

#[test]
fn matches_the_library() {
    let req = format!(r#"{{"law": "traditional", "lambda": 0.5, "monitor": null, {FEATURES}}}"#);
    let (code, out, err) = law(&req);
    assert_eq!(code, 0, "{err}");
    let v: LawReply = serde_json::from_str(&out).unwrap();
    assert_eq!((v.k, v.lambda_used), (0.0, 0.5));
    // Against the library on the same input.
    use servo::{Depths, Features, Law, LawInput, LawKind};
    let f = Features::from_slice(&[[-0.30, -0.15], [0.35, -0.20], [0.30, 0.25], [-0.36, 0.20]])
        .unwrap();
    let d = Features::from_slice(&servo::sim::TABLE_I).unwrap();
    let z = Depths::from_slice("depths", &[0.6; 4]).unwrap();
    let law = Law {
        kind: LawKind::Traditional,
        ..Law::default()
    };
    let u = law
        .unit_command(&LawInput {
            features: &f,
            desired: &d,
            depths: &z,
            desired_depths: None,
        })
        .unwrap()
        .per_unit_gain
        .scaled(0.5);
    for (got, want) in v.translation_m.iter().zip(u.translation.iter()) {
        // serde_json parses to within one ulp (no float_roundtrip feature).
        assert!((got - want).abs() <= 1e-15);
    }
}

/// `law` absent is the shipped default (the 2½-D law), which needs no depths beyond the
/// request's form; named, it gives the same command.
#[test]
fn the_default_law_is_the_shipped_one() {
    let monitor = r#""monitor": {"max_translation_step_mm": 200, "max_rotation_step_deg": 5}"#;
    let (code, out, err) = law(&format!(r#"{{"lambda": 0.6, {monitor}, {FEATURES}}}"#));
    assert_eq!(code, 0, "{err}");
    let named = law(&format!(
        r#"{{"law": "two-half-d", "lambda": 0.6, {monitor}, {FEATURES}}}"#
    ));
    assert_eq!((named.0, &named.1), (0, &out));
    let v: LawReply = serde_json::from_str(&out).unwrap();
    assert!(v.k > 1.0);
    assert_eq!(servo::LawKind::SHIPPED, servo::LawKind::TwoHalfD);
}

#[test]
fn bad_input_exits_2_with_one_line_and_no_stdout() {
    let cases = [
        ("not json", "invalid request"),
        (
            r#"{"law": "traditional", "lambda": 0.6, "monitor": null, "features": [[0,0],[0.1,0],[0.1,0.1]], "desired": [[0,0],[0.1,0],[0.1,0.1]], "depths": [1,1,1]}"#,
            "at least 4",
        ),
        (
            r#"{"law": "sideways", "lambda": 0.6, "monitor": null, "features": [], "desired": [], "depths": []}"#,
            "invalid request",
        ),
        (
            &format!(
                r#"{{"law": "traditional", "lambda": 0.6, "monitor": null, "bogus": 1, {FEATURES}}}"#
            ),
            "unknown field",
        ),
        (
            &format!(
                r#"{{"law": "traditional", "interaction": "desired", "lambda": 0.6, "monitor": null, {FEATURES}}}"#
            ),
            "desired depths",
        ),
        (
            &format!(
                r#"{{"law": "traditional", "lambda": 0.6, "monitor": {{"max_translation_step_mm": -1, "max_rotation_step_deg": 5}}, {FEATURES}}}"#
            ),
            "max_translation_step",
        ),
        (
            r#"{"law": "traditional", "lambda": 0.6, "monitor": null, "features": [[0,0],[0.1,0],[0.1,0.1],[0,0.1]], "desired": [[0,0],[0.1,0],[0.1,0.1],[0,0.1]], "depths": [1,1,-1,1]}"#,
            "positive depth",
        ),
        (
            &format!(
                r#"{{"law": "traditional", "translation_term": "full", "lambda": 0.6, "monitor": null, {FEATURES}}}"#
            ),
            "rotational-compensation law only",
        ),
        // The step limits are robot.toml's `[limits]` keys (one shared section): a key of it
        // misspelt is refused, and an out-of-range one is named like a config file's.
        (
            &format!(
                r#"{{"law": "traditional", "lambda": 0.6, "monitor": {{"max_rotation_deg": 5}}, {FEATURES}}}"#
            ),
            "unknown field `max_rotation_deg`",
        ),
        (
            &format!(
                r#"{{"law": "traditional", "lambda": 0.6, "monitor": {{"max_rotation_step_deg": 50}}, {FEATURES}}}"#
            ),
            "`monitor.max_rotation_step_deg` = 50: allowed (0, 45]",
        ),
        (
            &format!(
                r#"{{"law": "two-half-d", "lambda": 0.6, "monitor": null, "plane_normal": [0, 0, -1], {FEATURES}}}"#
            ),
            "invalid plane",
        ),
    ];
    for (req, needle) in cases {
        let (code, out, err) = law(req);
        assert_eq!(code, 2, "{req}: {err}");
        assert!(out.is_empty(), "{req}: stdout {out}");
        assert_eq!(err.trim_end().lines().count(), 1, "{req}: {err}");
        assert!(err.contains(needle), "{req}: stderr {err} lacks {needle}");
    }
}
