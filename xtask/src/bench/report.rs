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
    /// Per rate, transport and spin window: the medians over the repeats.
    #[serde(default)]
    pub summary: Vec<SummaryRow>,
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
    /// iceoryx2's `[ipc] event`: `"socket"` or `"semaphore"` (absent over UDS).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub event: Option<String>,
    /// Which repeat of the sweep (0-based).
    #[serde(default)]
    pub repeat: usize,
    /// The 1-minute load average at the end of the run.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub load_1min: Option<f64>,
    /// CPU time stolen by the hypervisor during the run, % of all CPU time (`/proc/stat`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub steal_pct: Option<f64>,
    /// CPU time not idle during the run (the bench's daemons and everything else), %.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub busy_pct: Option<f64>,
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
    /// iceoryx2 / UDS per quantile, on an iceoryx2 run beside a UDS run (same rate, spin
    /// window and repeat).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub iceoryx2_over_uds: Option<Ratios>,
    /// Semaphore event / socket event per quantile, on a semaphore run beside a socket run.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub semaphore_over_socket: Option<Ratios>,
}

impl RateRun {
    /// `iceoryx2-socket`, `iceoryx2-semaphore` or `uds`.
    pub fn variant(&self) -> String {
        match &self.event {
            Some(e) => format!("{}-{e}", self.transport),
            None => self.transport.clone(),
        }
    }

    fn beside(&self, other: &RateRun) -> bool {
        self.rate_hz == other.rate_hz
            && self.spin_window_us == other.spin_window_us
            && self.repeat == other.repeat
    }
}

/// Fills the ratios of every iceoryx2 run to the UDS run (and of every semaphore run to the
/// socket run) beside it.
pub fn add_ratios(runs: &mut [RateRun]) {
    let all = runs.to_vec();
    for (r, me) in runs.iter_mut().zip(&all) {
        let find = |v: &str| all.iter().find(|o| o.beside(me) && o.variant() == v);
        if me.transport == "iceoryx2" {
            r.iceoryx2_over_uds = find("uds").map(|u| Ratios::of(me, u));
        }
        if me.event.as_deref() == Some("semaphore") {
            r.semaphore_over_socket = find("iceoryx2-socket").map(|u| Ratios::of(me, u));
        }
    }
}

/// One rate, transport and spin window over the repeats.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SummaryRow {
    pub rate_hz: f64,
    pub variant: String,
    pub spin_window_us: u32,
    pub repeats: usize,
    /// Medians over the repeats of each run's e2e p50 and p99.9, and of its hop p50 (µs).
    pub e2e_p50_median_us: Option<f64>,
    pub e2e_p999_median_us: Option<f64>,
    pub hop_p50_median_us: Option<f64>,
    /// Repeats in which this iceoryx2 run's e2e p50 (p99.9) was below the UDS run's.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub beat_uds_p50: Option<usize>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub beat_uds_p999: Option<usize>,
    /// Summed over the repeats.
    pub lost: u64,
    pub too_late: u64,
    /// Median steal over the repeats, %.
    pub steal_pct_median: Option<f64>,
}

fn median(mut v: Vec<f64>) -> Option<f64> {
    v.retain(|x| x.is_finite());
    v.sort_by(f64::total_cmp);
    let n = v.len();
    match n {
        0 => None,
        _ if n % 2 == 1 => Some(v[n / 2]),
        _ => Some(f64::midpoint(v[n / 2 - 1], v[n / 2])),
    }
}

/// The summary rows, in the order the runs first appear.
pub fn summarise(runs: &[RateRun]) -> Vec<SummaryRow> {
    let mut out: Vec<SummaryRow> = Vec::new();
    for r in runs {
        let key = (r.rate_hz, r.variant(), r.spin_window_us);
        if out
            .iter()
            .any(|s| (s.rate_hz, s.variant.clone(), s.spin_window_us) == key)
        {
            continue;
        }
        let same: Vec<&RateRun> = runs
            .iter()
            .filter(|o| (o.rate_hz, o.variant(), o.spin_window_us) == key)
            .collect();
        let of = |f: &dyn Fn(&RateRun) -> Option<f64>| {
            median(same.iter().filter_map(|r| f(r)).collect())
        };
        let beat = |f: &dyn Fn(&Ratios) -> Option<f64>| {
            (r.transport == "iceoryx2").then(|| {
                same.iter()
                    .filter(|r| {
                        r.iceoryx2_over_uds
                            .as_ref()
                            .and_then(f)
                            .is_some_and(|x| x < 1.0)
                    })
                    .count()
            })
        };
        out.push(SummaryRow {
            rate_hz: r.rate_hz,
            variant: r.variant(),
            spin_window_us: r.spin_window_us,
            repeats: same.len(),
            e2e_p50_median_us: of(&|r| r.e2e_us.quantiles.p50),
            e2e_p999_median_us: of(&|r| r.e2e_us.quantiles.p999),
            hop_p50_median_us: of(&|r| r.hop_us.quantiles.p50),
            beat_uds_p50: beat(&|q| q.e2e.p50),
            beat_uds_p999: beat(&|q| q.e2e.p999),
            lost: same.iter().map(|r| r.lost).sum(),
            too_late: same.iter().map(|r| r.too_late).sum(),
            steal_pct_median: of(&|r| r.steal_pct),
        });
    }
    out
}

pub fn print_summary(rows: &[SummaryRow]) {
    println!(
        "
{:>8}  {:>19} {:>5} {:>4}  {:>9} {:>11} {:>9}  {:>10} {:>5} {:>8} {:>7}",
        "rate",
        "transport",
        "spin",
        "runs",
        "e2e p50",
        "e2e p99.9",
        "hop p50",
        "beat UDS",
        "lost",
        "too late",
        "steal%"
    );
    let f = |v: Option<f64>| v.map_or("-".into(), |v| format!("{v:.1}"));
    for r in rows {
        let beat = match (r.beat_uds_p50, r.beat_uds_p999) {
            (Some(a), Some(b)) => format!("{a}/{b} of {}", r.repeats),
            _ => "-".into(),
        };
        println!(
            "{:>5} Hz  {:>19} {:>5} {:>4}  {:>9} {:>11} {:>9}  {:>10} {:>5} {:>8} {:>7}",
            r.rate_hz,
            r.variant,
            r.spin_window_us,
            r.repeats,
            f(r.e2e_p50_median_us),
            f(r.e2e_p999_median_us),
            f(r.hop_p50_median_us),
            beat,
            r.lost,
            r.too_late,
            f(r.steal_pct_median)
        );
    }
    println!("(medians over the repeats, µs; beat UDS: repeats with a lower e2e p50 / p99.9)");
}

/// The `cpu` line of `/proc/stat` (all cores, in clock ticks).
#[derive(Debug, Clone, Copy)]
pub struct CpuTimes {
    total: u64,
    idle: u64,
    steal: u64,
}

/// A [`CpuTimes`] difference as shares of the time that passed.
#[derive(Debug, Clone, Copy)]
pub struct CpuShare {
    pub steal_pct: f64,
    pub busy_pct: f64,
}

impl CpuTimes {
    pub fn read() -> Option<Self> {
        let text = std::fs::read_to_string("/proc/stat").ok()?;
        Self::parse(text.lines().next()?)
    }

    /// `cpu user nice system idle iowait irq softirq steal …`.
    fn parse(line: &str) -> Option<Self> {
        let mut it = line.split_whitespace();
        if it.next()? != "cpu" {
            return None;
        }
        let v: Vec<u64> = it.take(8).map(str::parse).collect::<Result<_, _>>().ok()?;
        if v.len() < 8 {
            return None;
        }
        Some(Self {
            total: v.iter().sum(),
            idle: v[3] + v[4],
            steal: v[7],
        })
    }

    pub fn since(&self, before: &Self) -> CpuShare {
        let total = self.total.saturating_sub(before.total).max(1) as f64;
        let pct = |x: u64| (x as f64 / total * 1000.0).round() / 10.0;
        CpuShare {
            steal_pct: pct(self.steal.saturating_sub(before.steal)),
            busy_pct: pct((self.total.saturating_sub(before.total))
                .saturating_sub(self.idle.saturating_sub(before.idle))),
        }
    }
}

/// The 1-minute load average.
pub fn load_1min() -> Option<f64> {
    std::fs::read_to_string("/proc/loadavg")
        .ok()?
        .split_whitespace()
        .next()?
        .parse()
        .ok()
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
        let label = format!("{} Hz", r.rate_hz);
        println!(
            "{label:>11}  {} spin {} µs, repeat {}, load {}, steal {} %",
            r.variant(),
            r.spin_window_us,
            r.repeat,
            r.load_1min.map_or("?".into(), |l| l.to_string()),
            r.steal_pct.map_or("?".into(), |s| s.to_string())
        );
        let label = "";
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

    /// A 5 s run at 100 Hz on `transport` (and `event`) with nothing measured.
    fn a_run(transport: &str, event: Option<&str>) -> RateRun {
        RateRun {
            rate_hz: 100.0,
            transport: transport.into(),
            event: event.map(Into::into),
            repeat: 0,
            load_1min: None,
            steal_pct: None,
            busy_pct: None,
            duration_s: 5.0,
            sched_fifo_priority: 0,
            mlockall: false,
            busy_poll: vec![],
            spin_window_us: 0,
            pin_controller: false,
            hop_us: Percentiles::default(),
            e2e_us: Percentiles::default(),
            step_us: Percentiles::default(),
            late: 0,
            late_threshold_us: 2000.0,
            too_late: 0,
            lost: 0,
            unanswered: 0,
            frames_received: 1,
            commands_received: 1,
            iceoryx2_over_uds: None,
            semaphore_over_socket: None,
        }
    }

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
            hop_us: hop,
            e2e_us: e2e,
            ..a_run("iceoryx2", Some("socket"))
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

    #[test]
    fn steal_and_busy_shares_come_from_proc_stat_differences() {
        let a = CpuTimes::parse("cpu  100 0 50 800 50 0 0 0 0 0").unwrap();
        let b = CpuTimes::parse("cpu  200 0 100 1500 100 0 0 100 0 0").unwrap();
        // 1000 ticks passed: 150 user+system, 750 idle+iowait, 100 stolen.
        let s = b.since(&a);
        assert_eq!((s.steal_pct, s.busy_pct), (10.0, 25.0));
        assert!(CpuTimes::parse("cpu0 1 2 3").is_none());
    }

    #[test]
    fn the_summary_takes_medians_and_counts_the_repeats_that_beat_uds() {
        let run = |variant: &str, repeat, p50: f64| {
            let (transport, event) = match variant {
                "uds" => ("uds", None),
                e => ("iceoryx2", Some(e)),
            };
            RateRun {
                repeat,
                steal_pct: Some(1.0),
                e2e_us: Percentiles {
                    count: 1,
                    min: Some(p50),
                    quantiles: Quantiles {
                        p50: Some(p50),
                        p999: Some(p50 * 10.0),
                        ..Quantiles::default()
                    },
                },
                ..a_run(transport, event)
            }
        };
        let mut runs = vec![];
        for (k, sem) in [50.0, 70.0, 200.0].into_iter().enumerate() {
            runs.push(run("semaphore", k, sem));
            runs.push(run("socket", k, 150.0));
            runs.push(run("uds", k, 100.0));
        }
        add_ratios(&mut runs);
        assert_eq!(runs[0].semaphore_over_socket.unwrap().e2e.p50, Some(0.33));
        let s = summarise(&runs);
        assert_eq!(s.len(), 3);
        assert_eq!(s[0].variant, "iceoryx2-semaphore");
        assert_eq!(s[0].e2e_p50_median_us, Some(70.0));
        assert_eq!((s[0].beat_uds_p50, s[0].beat_uds_p999), (Some(2), Some(2)));
        assert_eq!(s[1].beat_uds_p50, Some(0));
        assert_eq!(s[2].beat_uds_p50, None, "UDS is not compared with itself");
    }
}
