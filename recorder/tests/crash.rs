//! Crash-safe recording: a recording cut anywhere reads up to its last complete chunk, and
//! `recover` makes a complete file of it; a vs-record killed with SIGKILL leaves a file whose
//! chunks were closed on time, which vs-record recover and vs-replay read.
#![allow(clippy::unwrap_used, clippy::expect_used)] // a panic is a test's failure report

use std::io::Cursor;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use ipc_types::ipc::{IpcSettings, Sender, open_node};
use ipc_types::{FeatureFrame, Header, PoseCommand, RobotState, services};
use recorder::writer::{Options, RecordingWriter};
use recorder::{Entry, Recorded};

fn scratch(name: &str) -> PathBuf {
    use std::os::unix::fs::DirBuilderExt;
    let d = std::env::temp_dir().join(format!("vservo-crash-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::DirBuilder::new()
        .recursive(true)
        .mode(0o700)
        .create(&d)
        .unwrap();
    d
}

fn frame(seq: u64, t: u64) -> FeatureFrame {
    let mut f = FeatureFrame {
        header: Header { seq, stamp_ns: t },
        frame_seq: seq,
        capture_ns: t.saturating_sub(1_000_000),
        ..Default::default()
    };
    f.set_valid_points((0..4).map(|k| {
        let x = f64::from(k) * 0.1 + seq as f64 * 1e-3;
        ([x, -x], [800.0 + 1000.0 * x, 600.0 - 500.0 * x])
    }));
    f
}

fn entries(n: u64) -> Vec<Entry> {
    (1..=n)
        .map(|i| {
            let t = 5_000_000_000 + i * 10_000_000;
            let msg = match i % 3 {
                0 => Recorded::Frame(frame(i, t)),
                1 => Recorded::Command(PoseCommand {
                    header: Header {
                        seq: i,
                        stamp_ns: t,
                    },
                    k: 1.0 + i as f64,
                    ..Default::default()
                }),
                _ => Recorded::State(RobotState {
                    header: Header {
                        seq: i,
                        stamp_ns: t,
                    },
                    translation_m: [0.5, 0.0, i as f64 * 1e-3],
                    rotation_xyzw: [0.0, 0.0, 0.0, 1.0],
                    ..Default::default()
                }),
            };
            Entry { log_time: t, msg }
        })
        .collect()
}

fn seq(e: &Entry) -> u64 {
    match e.msg {
        Recorded::Frame(m) => m.header.seq,
        Recorded::Command(m) => m.header.seq,
        Recorded::State(m) => m.header.seq,
        Recorded::Status(m) => m.header.seq,
    }
}

const CORE: [&str; 4] = [
    recorder::TOPIC_FEATURES,
    recorder::TOPIC_COMMAND,
    recorder::TOPIC_ROBOT_STATE,
    recorder::TOPIC_CONTROLLER_STATUS,
];

/// A recording of `n` messages whose chunks close every 4 messages (the writer's clock is
/// the message number), and the file offset at which each chunk ends with the number of
/// vservo messages up to it.
fn chunked(n: u64) -> (Vec<u8>, Vec<(usize, usize)>) {
    let opts = Options {
        chunk_interval_ns: 4,
        ..Options::default()
    };
    let mut w = RecordingWriter::new(Cursor::new(Vec::new()), opts).unwrap();
    for (i, e) in entries(n).iter().enumerate() {
        w.write(&e.msg, e.log_time, i as u64).unwrap();
        w.tick(i as u64 + 1).unwrap();
    }
    let bytes = w.finish_into().unwrap().into_inner();
    let summary = mcap::Summary::read(&bytes).unwrap().expect("a summary");
    let mut ends = Vec::new();
    let mut count = 0;
    for idx in &summary.chunk_indexes {
        count += summary
            .stream_chunk(&bytes, idx)
            .unwrap()
            .filter(|m| CORE.contains(&m.as_ref().unwrap().channel.topic.as_str()))
            .count();
        ends.push(((idx.chunk_start_offset + idx.chunk_length) as usize, count));
    }
    (bytes, ends)
}

#[test]
fn a_recording_cut_at_any_offset_reads_to_its_last_complete_chunk_and_recovers() {
    let dir = scratch("cut");
    let n = 120;
    let all = entries(n);
    let (bytes, ends) = chunked(n);
    assert!(ends.len() >= 25, "{} chunks", ends.len());
    // Every chunk boundary and its neighbours, and 150 offsets from a fixed-seed generator.
    let mut offsets: Vec<usize> = ends
        .iter()
        .flat_map(|&(e, _)| [e - 1, e, e + 1])
        .chain([0, 1, 7, 8, 9, 40, bytes.len() - 1])
        .collect();
    let mut x: u64 = 0x9E37_79B9_7F4A_7C15;
    for _ in 0..150 {
        x ^= x << 13;
        x ^= x >> 7;
        x ^= x << 17;
        offsets.push((x % bytes.len() as u64) as usize);
    }
    let cut = dir.join("cut.mcap");
    let fixed = dir.join("fixed.mcap");
    for &at in &offsets {
        std::fs::write(&cut, &bytes[..at]).unwrap();
        let r = match recorder::read_recording(&cut) {
            Ok(r) => r,
            // Not even the magic: not a recording.
            Err(e) => {
                assert!(at < 8, "cut at {at}: {e}");
                continue;
            }
        };
        assert!(r.truncated.is_some(), "cut at {at} of {}", bytes.len());
        // A prefix of what was written, losing at most the chunk the cut fell into.
        let got: Vec<u64> = r.entries.iter().map(seq).collect();
        let want: Vec<u64> = all[..got.len()].iter().map(seq).collect();
        assert_eq!(got, want, "cut at {at}");
        let complete = ends.iter().filter(|(e, _)| *e <= at).map(|(_, c)| *c).max();
        assert!(
            r.entries.len() >= complete.unwrap_or(0),
            "cut at {at}: {} messages, {complete:?} in complete chunks",
            r.entries.len()
        );
        // recover: a complete file (the strict reader, a summary) with the same messages.
        let rec = recorder::recover(&cut, &fixed).unwrap();
        assert!(rec.truncated.is_some());
        let out = std::fs::read(&fixed).unwrap();
        assert!(mcap::MessageStream::new(&out).unwrap().all(|m| m.is_ok()));
        assert!(mcap::Summary::read(&out).unwrap().is_some(), "cut at {at}");
        let again = recorder::read_recording(&fixed).unwrap();
        assert!(again.truncated.is_none());
        let seqs: Vec<u64> = again.entries.iter().map(seq).collect();
        assert_eq!(seqs, got, "cut at {at}");
    }
    // The whole file: complete, nothing lost.
    std::fs::write(&cut, &bytes).unwrap();
    let r = recorder::read_recording(&cut).unwrap();
    assert!(r.truncated.is_none());
    assert_eq!(r.entries.len(), all.len());
    // Damage that is not a cut is an error, not a silent truncation.
    let mut torn = bytes.clone();
    let mid = ends[3].0 - 40;
    torn[mid] ^= 0xff;
    std::fs::write(&cut, &torn).unwrap();
    assert!(recorder::read_recording(&cut).is_err(), "a bad chunk CRC");
    std::fs::remove_dir_all(&dir).ok();
}

fn wait_for_log(log: &Path, text: &str, timeout: Duration) {
    let t0 = Instant::now();
    while !std::fs::read_to_string(log).is_ok_and(|l| l.contains(text)) {
        assert!(
            t0.elapsed() < timeout,
            "no {text:?} in {}:\n{}",
            log.display(),
            std::fs::read_to_string(log).unwrap_or_default()
        );
        std::thread::sleep(Duration::from_millis(20));
    }
}

fn frame_seqs(path: &Path) -> (Vec<u64>, Option<String>) {
    match recorder::read_recording(path) {
        Ok(r) => (
            r.entries
                .iter()
                .filter_map(|e| match e.msg {
                    Recorded::Frame(f) => Some(f.frame_seq),
                    _ => None,
                })
                .collect(),
            r.truncated,
        ),
        Err(_) => (Vec::new(), None),
    }
}

#[test]
fn a_recorder_killed_with_sigkill_keeps_every_closed_chunk() {
    let dir = scratch("kill");
    let root = dir.join("iox2");
    let prefix = format!("vskill{}_", std::process::id());
    let out = dir.join("run.mcap");
    let log = dir.join("vs-record.log");
    let mut child = Command::new(env!("CARGO_BIN_EXE_vs-record"))
        .args(["--ipc-prefix", &prefix, "--ipc-root"])
        .arg(&root)
        .arg("--out")
        .arg(&out)
        .args(["--chunk-interval-ms", "200"])
        .stdout(Stdio::null())
        .stderr(std::fs::File::create(&log).unwrap())
        .spawn()
        .unwrap();
    wait_for_log(&log, "recording", Duration::from_secs(20));
    let settings = IpcSettings {
        prefix: prefix.clone(),
        root_path: Some(root.display().to_string()),
        ..IpcSettings::default()
    };
    let node = open_node("crash-test", &settings).unwrap();
    let tx = Sender::<FeatureFrame>::open(&node, services::FEATURES).unwrap();
    // Far less than a chunk's size limit (1 MiB): only the interval can close these chunks.
    let publish = |range: std::ops::RangeInclusive<u64>| {
        for i in range {
            tx.send(&frame(i, ipc_types::ipc::monotonic_ns())).unwrap();
            std::thread::sleep(Duration::from_millis(3));
        }
    };
    publish(1..=100);
    // The recorder is still running: frame 100 reaches the file only by a chunk closed on time.
    let t0 = Instant::now();
    loop {
        let (seqs, _) = frame_seqs(&out);
        if seqs.contains(&100) {
            break;
        }
        assert!(
            t0.elapsed() < Duration::from_secs(20),
            "frame 100 not in the file after {:?} (chunk interval 200 ms): {} frames",
            t0.elapsed(),
            seqs.len()
        );
        std::thread::sleep(Duration::from_millis(20));
    }
    publish(101..=150);
    child.kill().unwrap();
    child.wait().unwrap();

    let (seqs, truncated) = frame_seqs(&out);
    assert!(truncated.is_some(), "no footer after SIGKILL");
    assert!(seqs.windows(2).all(|w| w[0] < w[1]), "{seqs:?}");
    assert!(seqs.contains(&100), "{seqs:?}");
    // vs-record recover: a complete file with the same frames.
    let fixed = dir.join("fixed.mcap");
    let rec = Command::new(env!("CARGO_BIN_EXE_vs-record"))
        .arg("recover")
        .arg(&out)
        .arg(&fixed)
        .output()
        .unwrap();
    let rec_log = String::from_utf8_lossy(&rec.stderr);
    assert!(rec.status.success(), "{rec_log}");
    assert!(
        rec_log.contains("recovered a truncated recording"),
        "{rec_log}"
    );
    let bytes = std::fs::read(&fixed).unwrap();
    assert!(mcap::Summary::read(&bytes).unwrap().is_some());
    let (fixed_seqs, fixed_truncated) = frame_seqs(&fixed);
    assert_eq!(fixed_seqs, seqs);
    assert!(fixed_truncated.is_none());
    // vs-replay plays the truncated file itself (no controller: it plays without pacing).
    let replay_log = dir.join("vs-replay.log");
    let status = Command::new(env!("CARGO_BIN_EXE_vs-replay"))
        .arg("--in")
        .arg(&out)
        .args(["--ipc-prefix", &format!("{prefix}r"), "--ipc-root"])
        .arg(&root)
        .args(["--rate", "fast", "--start", "beginning", "--wait-s", "0"])
        .stderr(std::fs::File::create(&replay_log).unwrap())
        .status()
        .unwrap();
    let replay = std::fs::read_to_string(&replay_log).unwrap_or_default();
    assert!(status.success(), "{replay}");
    assert!(replay.contains("truncated"), "{replay}");
    assert!(
        replay.contains(&format!("played={}", seqs.len())),
        "{replay}"
    );
    drop(tx);
    drop(node);
    std::fs::remove_dir_all(&dir).ok();
}
