//! `target/bench/latency.json`, the bench's one output file, as types: written with them and
//! printed from them.

use hdrhistogram::Histogram;
use serde::{Deserialize, Serialize};

/// The whole file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct BenchReport {
    pub machine: Machine,
    pub quick: bool,
    pub runs: Vec<RateRun>,
    pub detect: Detection,
}

/// Where it ran: `load` after the runs, `load_before` before them (1, 5, 15 min averages).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Machine {
    pub cpu: String,
    pub cores: usize,
    pub kernel: String,
    pub load: String,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub load_before: Option<String>,
}

/// Quantiles of a histogram in µs (or, in [`RateRun::iceoryx2_over_uds`], ratios); absent
/// where there is none.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct Quantiles {
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub p50: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub p90: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub p99: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub p999: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub max: Option<f64>,
}

impl Quantiles {
    fn map2(a: &Self, b: &Self, f: impl Fn(f64, f64) -> Option<f64>) -> Self {
        let g = |x: Option<f64>, y: Option<f64>| x.zip(y).and_then(|(x, y)| f(x, y));
        Self {
            p50: g(a.p50, b.p50),
            p90: g(a.p90, b.p90),
            p99: g(a.p99, b.p99),
            p999: g(a.p999, b.p999),
            max: g(a.max, b.max),
        }
    }
}

/// A histogram of nanoseconds, summarised in µs (two decimals); only `count` when empty.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct Percentiles {
    pub count: u64,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub min: Option<f64>,
    #[serde(flatten)]
    pub quantiles: Quantiles,
}

impl Percentiles {
    pub fn of(h: &Histogram<u64>) -> Self {
        if h.is_empty() {
            return Self::default();
        }
        let us = |ns: u64| Some((ns as f64 / 1000.0 * 100.0).round() / 100.0);
        Self {
            count: h.len(),
            min: us(h.min()),
            quantiles: Quantiles {
                p50: us(h.value_at_quantile(0.5)),
                p90: us(h.value_at_quantile(0.9)),
                p99: us(h.value_at_quantile(0.99)),
                p999: us(h.value_at_quantile(0.999)),
                max: us(h.max()),
            },
        }
    }

    /// Min, quantiles, max and count as table cells.
    pub fn cells(&self) -> String {
        let f = |v: Option<f64>| v.map_or("-".into(), |v| format!("{v:.1}"));
        let q = &self.quantiles;
        format!(
            "{:>8} {:>8} {:>8} {:>8} {:>8} {:>8} {:>7}",
            f(self.min),
            f(q.p50),
            f(q.p90),
            f(q.p99),
            f(q.p999),
            f(q.max),
            self.count
        )
    }
}

/// One rate on one transport.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RateRun {
    pub rate_hz: f64,
    /// `"iceoryx2"` or `"uds"`.
    pub transport: String,
    pub duration_s: f64,
    pub sched_fifo_priority: u8,
    pub mlockall: bool,
    pub busy_poll: Vec<String>,
    pub spin_window_us: u32,
    pub pin_controller: bool,
    /// Controller receive − FeatureFrame.publish_ns.
    pub hop_us: Percentiles,
    /// Robot receive of the answering PoseCommand − the frame's publish_ns.
    pub e2e_us: Percentiles,
    /// The controller's frame received → command computed.
    pub step_us: Percentiles,
    pub late: u64,
    pub late_threshold_us: f64,
    pub too_late: u64,
    pub lost: u64,
    pub unanswered: usize,
    pub frames_received: usize,
    pub commands_received: usize,
    /// iceoryx2 / UDS per quantile, on the iceoryx2 run of a rate measured on both.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub iceoryx2_over_uds: Option<Ratios>,
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Ratios {
    pub hop: Quantiles,
    pub e2e: Quantiles,
}

impl Ratios {
    /// `ice / uds` per quantile, two decimals.
    pub fn of(ice: &RateRun, uds: &RateRun) -> Self {
        let r = |a: &Percentiles, b: &Percentiles| {
            Quantiles::map2(&a.quantiles, &b.quantiles, |a, b| {
                (b > 0.0).then(|| (a / b * 100.0).round() / 100.0)
            })
        };
        Self {
            hop: r(&ice.hop_us, &uds.hop_us),
            e2e: r(&ice.e2e_us, &uds.e2e_us),
        }
    }
}

/// Corner detection in the camera daemon: the headline figure of each stage from its own run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Detection {
    pub source: String,
    pub rate_hz: f64,
    /// Width and height of the rendered images.
    pub image_px: [Option<i64>; 2],
    pub duration_s: f64,
    pub track_us: Percentiles,
    pub roi_us: Percentiles,
    pub full_frame_us: Percentiles,
    /// The marker detector (`camera-sim-aruco.toml`), full frame every time.
    #[serde(default)]
    pub aruco_full_frame_us: Percentiles,
    pub runs: Vec<DetectRun>,
}

/// One run with `detector.first_stage` set.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DetectRun {
    pub first_stage: String,
    pub frames: u64,
    pub frames_received: usize,
    pub commands_received: usize,
    /// Every stage that produced a frame in this run (fallbacks included).
    pub by_stage_us: ByStage,
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ByStage {
    pub track: Percentiles,
    pub roi: Percentiles,
    pub full_frame: Percentiles,
}

impl ByStage {
    /// In stage order (the camera log's stage code − 1).
    pub fn of(h: &[Histogram<u64>; 3]) -> Self {
        Self {
            track: Percentiles::of(&h[0]),
            roi: Percentiles::of(&h[1]),
            full_frame: Percentiles::of(&h[2]),
        }
    }
}

pub fn print_runs(runs: &[RateRun]) {
    println!(
        "\n{:>11}  {:>5}  {:>8} {:>8} {:>8} {:>8} {:>8} {:>8} {:>7}  {:>5} {:>8} {:>5} {:>10}",
        "rate",
        "what",
        "min µs",
        "p50",
        "p90",
        "p99",
        "p99.9",
        "max",
        "count",
        "late",
        "too late",
        "lost",
        "unanswered"
    );
    for r in runs {
        let label = format!(
            "{} Hz{}",
            r.rate_hz,
            if r.transport == "uds" { " UDS" } else { "" }
        );
        let tail = format!(
            "  {:>5} {:>8} {:>5} {:>10}",
            r.late, r.too_late, r.lost, r.unanswered
        );
        println!("{label:>11}  {:>5}  {}{tail}", "hop", r.hop_us.cells());
        println!("{:>11}  {:>5}  {}", "", "e2e", r.e2e_us.cells());
        println!("{:>11}  {:>5}  {}", "", "step", r.step_us.cells());
    }
}

pub fn print_detection(d: &Detection) {
    let px = d.image_px.map(|v| v.map_or("?".into(), |v| v.to_string()));
    println!(
        "\ncorner detection in vs-camera ({} at {} Hz, image {} × {}):",
        d.source, d.rate_hz, px[0], px[1]
    );
    println!(
        "{:>11}  {:>8} {:>8} {:>8} {:>8} {:>8} {:>8} {:>7}",
        "stage", "min µs", "p50", "p90", "p99", "p99.9", "max", "count"
    );
    for (key, h) in [
        ("track", &d.track_us),
        ("roi", &d.roi_us),
        ("full_frame", &d.full_frame_us),
        ("aruco", &d.aruco_full_frame_us),
    ] {
        println!("{key:>11}  {}", h.cells());
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn percentiles_are_in_microseconds_and_an_empty_histogram_has_only_a_count() {
        let mut h = Histogram::<u64>::new_with_bounds(1, 100_000_000_000, 3).unwrap();
        for ns in [1_000u64, 2_000, 3_000] {
            h.record(ns).unwrap();
        }
        let p = Percentiles::of(&h);
        let v = serde_json::to_value(p).unwrap();
        assert_eq!(v["count"], 3);
        assert_eq!(v["min"], 1.0);
        assert_eq!(v["p50"], 2.0);
        assert_eq!(v["max"], 3.0);
        assert_eq!(serde_json::from_value::<Percentiles>(v).unwrap(), p);
        let empty = Percentiles::of(&Histogram::new_with_bounds(1, 1000, 3).unwrap());
        assert_eq!(
            serde_json::to_string(&empty).unwrap(),
            "{\"count\":0}",
            "an empty histogram is just its count"
        );
    }

    #[test]
    fn ratios_skip_quantiles_missing_on_either_side() {
        let p = |p50: Option<f64>, max| Percentiles {
            count: 1,
            min: Some(1.0),
            quantiles: Quantiles {
                p50,
                max,
                ..Quantiles::default()
            },
        };
        let run = |hop, e2e| RateRun {
            rate_hz: 100.0,
            transport: "iceoryx2".into(),
            duration_s: 5.0,
            sched_fifo_priority: 0,
            mlockall: false,
            busy_poll: vec![],
            spin_window_us: 0,
            pin_controller: false,
            hop_us: hop,
            e2e_us: e2e,
            step_us: Percentiles::default(),
            late: 0,
            late_threshold_us: 2000.0,
            too_late: 0,
            lost: 0,
            unanswered: 0,
            frames_received: 1,
            commands_received: 1,
            iceoryx2_over_uds: None,
        };
        let ice = run(p(Some(30.0), Some(90.0)), p(Some(10.0), None));
        let uds = run(p(Some(60.0), Some(0.0)), p(Some(40.0), Some(50.0)));
        let r = Ratios::of(&ice, &uds);
        assert_eq!((r.hop.p50, r.hop.max), (Some(0.5), None));
        assert_eq!((r.e2e.p50, r.e2e.max), (Some(0.25), None));
        let mut ice = ice;
        ice.iceoryx2_over_uds = Some(r);
        let text = serde_json::to_string(&ice).unwrap();
        let v: serde_json::Value = serde_json::from_str(&text).unwrap();
        assert_eq!(v["iceoryx2_over_uds"]["hop"]["p50"], 0.5);
        assert!(v["iceoryx2_over_uds"]["hop"].get("max").is_none());
        assert_eq!(v["hop_us"]["p50"], 30.0);
        assert_eq!(serde_json::from_str::<RateRun>(&text).unwrap(), ice);
    }
}
