//! vs-record and vs-replay refuse bad input with an error naming the file (and, since this
//! package has an integration test, `cargo test --workspace` builds both binaries for the
//! daemon tests in tests/, which spawn them).
#![allow(clippy::unwrap_used, clippy::expect_used)] // a panic is a test's failure report

use std::process::Command;

fn run(bin: &str, args: &[&str]) -> (Option<i32>, String) {
    let out = Command::new(bin)
        .args(args)
        .output()
        .expect("running the binary");
    (
        out.status.code(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

#[test]
fn vs_replay_names_a_missing_or_unreadable_recording() {
    let dir = std::env::temp_dir().join(format!("vservo-recorder-cli-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("temp dir");
    let missing = dir.join("missing.mcap");
    let garbage = dir.join("garbage.mcap");
    std::fs::write(&garbage, b"not an mcap file\n").expect("writing");
    for (path, why) in [
        (&missing, "No such file"),
        (&garbage, "not a readable MCAP file"),
    ] {
        let p = path.display().to_string();
        let (code, err) = run(
            env!("CARGO_BIN_EXE_vs-replay"),
            &["--in", &p, "--ipc-prefix", "vscli_"],
        );
        assert_eq!(code, Some(1), "{err}");
        assert!(err.contains(&p) && err.contains(why), "{err}");
    }
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn vs_record_names_an_output_it_cannot_create() {
    let out = "/nonexistent-vservo-dir/x.mcap";
    let (code, err) = run(
        env!("CARGO_BIN_EXE_vs-record"),
        &["--ipc-prefix", "vscli_", "--out", out],
    );
    assert_eq!(code, Some(1), "{err}");
    assert!(err.contains(out), "{err}");
}
