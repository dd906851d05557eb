//! PNG figures of one paper run, like the paper's Fig 3–6 (proposed) and 8–11 (traditional).

use std::path::Path;
use std::sync::OnceLock;

use anyhow::{Result, anyhow};
use plotters::coord::Shift;
use plotters::coord::types::RangedCoordf64;
use plotters::prelude::*;
use plotters::style::FontStyle;
use servo::sim::Scene;

use super::paper::LawRun;

/// DejaVu Sans from Debian's fonts-dejavu-core (part of the machine image). Text is drawn with
/// ab_glyph so that no font library is linked; the file is read once and kept for the process.
const FONT_PATHS: [&str; 2] = [
    "/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf",
    "/usr/share/fonts/dejavu/DejaVuSans.ttf",
];
const FONT: &str = "sans-serif";

fn ensure_font() -> Result<()> {
    static DONE: OnceLock<Result<(), String>> = OnceLock::new();
    DONE.get_or_init(|| {
        let bytes = FONT_PATHS
            .iter()
            .find_map(|p| std::fs::read(p).ok())
            .ok_or_else(|| {
                format!(
                    "no font for the figures at {}: install fonts-dejavu-core or pass --no-figures",
                    FONT_PATHS.join(" or ")
                )
            })?;
        let bytes: &'static [u8] = Box::leak(bytes.into_boxed_slice());
        plotters::style::register_font(FONT, FontStyle::Normal, bytes)
            .map_err(|_| "DejaVuSans.ttf is not a usable font".to_string())
    })
    .clone()
    .map_err(|e| anyhow!(e))
}

/// Plotters errors borrow the backend; keep their text only.
fn err<E: std::fmt::Display>(what: &str) -> impl FnOnce(E) -> anyhow::Error + '_ {
    move |e| anyhow!("{what}: {e}")
}

const SIZE: (u32, u32) = (900, 620);

fn point_colors() -> [RGBColor; 4] {
    [
        RGBColor(31, 119, 180),
        RGBColor(214, 39, 40),
        RGBColor(44, 160, 44),
        RGBColor(148, 103, 189),
    ]
}

fn axis_colors() -> [RGBColor; 3] {
    [
        RGBColor(214, 39, 40),
        RGBColor(44, 160, 44),
        RGBColor(31, 119, 180),
    ]
}

/// Range of `values` padded by 5 % (and at least ±`min_half` around its centre).
fn padded(values: impl Iterator<Item = f64>, min_half: f64) -> std::ops::Range<f64> {
    let (lo, hi) = values
        .filter(|v| v.is_finite())
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), v| {
            (a.min(v), b.max(v))
        });
    if !lo.is_finite() {
        return -min_half..min_half;
    }
    let c = 0.5 * (lo + hi);
    let half = (0.5 * (hi - lo) * 1.05).max(min_half);
    (c - half)..(c + half)
}

/// A white figure of `size` pixels, written to `path` by `present`.
fn canvas(path: &Path, size: (u32, u32)) -> Result<DrawingArea<BitMapBackend<'_>, Shift>> {
    let root = BitMapBackend::new(path, size).into_drawing_area();
    root.fill(&WHITE).map_err(err("fill"))?;
    Ok(root)
}

type Chart2d<'a, 'b> =
    ChartContext<'a, BitMapBackend<'b>, Cartesian2d<RangedCoordf64, RangedCoordf64>>;

/// The axes and grid every 2-D figure draws.
fn mesh(chart: &mut Chart2d, x_desc: &str, y_desc: &str) -> Result<()> {
    chart
        .configure_mesh()
        .x_desc(x_desc)
        .y_desc(y_desc)
        .label_style((FONT, 14))
        .light_line_style(WHITE)
        .draw()
        .map_err(err("mesh"))
}

/// One labelled line and its markers' legend entry.
fn labelled_line(
    chart: &mut Chart2d,
    pts: &[(f64, f64)],
    style: ShapeStyle,
    label: impl Into<String>,
) -> Result<()> {
    chart
        .draw_series(LineSeries::new(pts.to_vec(), style))
        .map_err(err("series"))?
        .label(label)
        .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 18, y)], style));
    Ok(())
}

/// A filled circle of `radius` at each of `pts`.
fn dots(chart: &mut Chart2d, pts: &[(f64, f64)], radius: u32, c: RGBColor) -> Result<()> {
    chart
        .draw_series(pts.iter().map(|&p| Circle::new(p, radius, c.filled())))
        .map_err(err("markers"))?;
    Ok(())
}

/// The legend box every 2-D figure draws, at `position`.
fn legend<'a>(chart: &mut Chart2d<'a, 'a>, position: SeriesLabelPosition) -> Result<()> {
    chart
        .configure_series_labels()
        .label_font((FONT, 13))
        .background_style(WHITE.mix(0.8))
        .border_style(BLACK)
        .position(position)
        .draw()
        .map_err(err("legend"))
}

pub fn paper_figures(
    out: &Path,
    lr: &LawRun,
    desired_px: &[[f64; 2]],
    scene: &Scene,
) -> Result<()> {
    ensure_font()?;
    let id = lr.variant.id;
    features(&out.join(format!("paper_{id}_features.png")), lr)?;
    image(
        &out.join(format!("paper_{id}_image.png")),
        lr,
        desired_px,
        scene,
    )?;
    pose(&out.join(format!("paper_{id}_pose.png")), lr)?;
    trajectory(&out.join(format!("paper_{id}_trajectory.png")), lr)?;
    Ok(())
}

/// Fig 3 / 8: feature errors on the normalized image plane per observation.
fn features(path: &Path, lr: &LawRun) -> Result<()> {
    let root = canvas(path, SIZE)?;
    let n = lr.obs.len();
    let errs: Vec<Vec<[f64; 2]>> = lr.obs.iter().map(|o| o.feature_error.clone()).collect();
    let y = padded(errs.iter().flatten().flat_map(|e| [e[0], e[1]]), 0.03);
    let mut chart = ChartBuilder::on(&root)
        .caption(
            format!("{}: feature errors (normalized image plane)", lr.variant.id),
            (FONT, 22),
        )
        .margin(12)
        .x_label_area_size(40)
        .y_label_area_size(60)
        .build_cartesian_2d(0f64..(n.max(2) - 1) as f64, y)
        .map_err(err("chart"))?;
    mesh(&mut chart, "step (0 = before the probe)", "s - s*")?;
    for (i, c) in point_colors().into_iter().enumerate() {
        for (axis, name) in [(0, "x"), (1, "y")] {
            let pts: Vec<(f64, f64)> = errs
                .iter()
                .enumerate()
                .filter_map(|(k, e)| e.get(i).map(|v| (k as f64, v[axis])))
                .collect();
            let style = if axis == 0 {
                c.stroke_width(2)
            } else {
                c.mix(0.6).stroke_width(1)
            };
            labelled_line(&mut chart, &pts, style, format!("{name}{}", i + 1))?;
            if axis == 0 {
                dots(&mut chart, &pts, 3, c)?;
            } else {
                chart
                    .draw_series(pts.iter().map(|&p| TriangleMarker::new(p, 4, c)))
                    .map_err(err("markers"))?;
            }
        }
    }
    legend(&mut chart, SeriesLabelPosition::UpperRight)?;
    root.present().map_err(err("write"))?;
    Ok(())
}

/// Fig 4 / 9: feature trajectories on the image (pixels), desired positions filled.
fn image(path: &Path, lr: &LawRun, desired_px: &[[f64; 2]], scene: &Scene) -> Result<()> {
    let (w, h) = (
        f64::from(scene.intrinsics.width),
        f64::from(scene.intrinsics.height),
    );
    let root = canvas(path, (900, 740))?;
    let mut chart = ChartBuilder::on(&root)
        .caption(
            format!(
                "{}: feature trajectories (filled: desired, hollow: start)",
                lr.variant.id
            ),
            (FONT, 20),
        )
        .margin(12)
        .x_label_area_size(40)
        .y_label_area_size(60)
        // Image rows grow downwards.
        .build_cartesian_2d(0f64..w, h..0f64)
        .map_err(err("chart"))?;
    mesh(&mut chart, "u (px)", "v (px)")?;
    for (i, c) in point_colors().into_iter().enumerate() {
        let pts: Vec<(f64, f64)> = lr
            .obs
            .iter()
            .filter_map(|o| o.pixels.get(i).map(|p| (p[0], p[1])))
            .collect();
        labelled_line(
            &mut chart,
            &pts,
            c.stroke_width(2),
            format!("point {}", i + 1),
        )?;
        dots(&mut chart, &pts, 2, c)?;
        if let Some(&p0) = pts.first() {
            chart
                .draw_series([Circle::new(p0, 7, c.stroke_width(2))])
                .map_err(err("start"))?;
        }
        if let Some(d) = desired_px.get(i) {
            chart
                .draw_series([Circle::new((d[0], d[1]), 8, c.filled())])
                .map_err(err("desired"))?;
        }
    }
    legend(&mut chart, SeriesLabelPosition::MiddleMiddle)?;
    root.present().map_err(err("write"))?;
    Ok(())
}

/// Fig 5 / 10: end-effector position (a) and orientation (b) errors per observation.
fn pose(path: &Path, lr: &LawRun) -> Result<()> {
    let root = canvas(path, (900, 820))?;
    let panels = root.split_evenly((2, 1));
    let n = lr.obs.len();
    let parts = [
        (
            0usize,
            "(a) end-effector position error",
            "mm",
            ["x", "y", "z"],
        ),
        (
            3,
            "(b) end-effector orientation error",
            "deg",
            ["rx", "ry", "rz"],
        ),
    ];
    for (panel, (first, title, unit, names)) in panels.iter().zip(parts) {
        let y = padded(
            lr.obs
                .iter()
                .flat_map(|o| o.ee_error[first..first + 3].to_vec()),
            1.0,
        );
        let mut chart = ChartBuilder::on(panel)
            .caption(format!("{}: {title}", lr.variant.id), (FONT, 20))
            .margin(10)
            .x_label_area_size(36)
            .y_label_area_size(60)
            .build_cartesian_2d(0f64..(n.max(2) - 1) as f64, y)
            .map_err(err("chart"))?;
        mesh(&mut chart, "step (0 = before the probe)", unit)?;
        for (j, c) in axis_colors().into_iter().enumerate() {
            let pts: Vec<(f64, f64)> = lr
                .obs
                .iter()
                .enumerate()
                .map(|(k, o)| (k as f64, o.ee_error[first + j]))
                .collect();
            labelled_line(&mut chart, &pts, c.stroke_width(2), names[j])?;
            dots(&mut chart, &pts, 3, c)?;
        }
        legend(&mut chart, SeriesLabelPosition::UpperRight)?;
    }
    root.present().map_err(err("write"))?;
    Ok(())
}

/// Fig 6 / 11: the end-effector's trajectory in the desired end-effector frame (mm).
fn trajectory(path: &Path, lr: &LawRun) -> Result<()> {
    let root = canvas(path, (900, 760))?;
    let pts: Vec<(f64, f64, f64)> = lr
        .obs
        .iter()
        .map(|o| (o.ee_error[0], o.ee_error[1], o.ee_error[2]))
        .collect();
    let all = || pts.iter().flat_map(|p| [p.0, p.1, p.2]).chain([0.0]);
    // One scale for the three axes so the path's shape is not distorted.
    let r = padded(all(), 10.0);
    let half = 0.5 * (r.end - r.start);
    let centre = |f: fn(&(f64, f64, f64)) -> f64| {
        let (lo, hi) = pts
            .iter()
            .map(f)
            .chain([0.0])
            .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), v| {
                (a.min(v), b.max(v))
            });
        0.5 * (lo + hi)
    };
    let (cx, cy, cz) = (centre(|p| p.0), centre(|p| p.1), centre(|p| p.2));
    let mut chart = ChartBuilder::on(&root)
        .caption(
            format!(
                "{}: end-effector trajectory, mm (desired frame; x red, y green, z blue axes)",
                lr.variant.id
            ),
            (FONT, 18),
        )
        .margin(16)
        .build_cartesian_3d(
            (cx - half)..(cx + half),
            (cy - half)..(cy + half),
            (cz - half)..(cz + half),
        )
        .map_err(err("chart"))?;
    chart.with_projection(|mut pb| {
        pb.yaw = 0.6;
        pb.pitch = 0.35;
        pb.scale = 0.8;
        pb.into_matrix()
    });
    chart
        .configure_axes()
        .label_style((FONT, 12))
        .light_grid_style(BLACK.mix(0.1))
        .max_light_lines(3)
        .draw()
        .map_err(err("axes"))?;
    let [rx, gy, bz] = axis_colors();
    let l = half * 0.3;
    for (end, c) in [
        ((l, 0.0, 0.0), rx),
        ((0.0, l, 0.0), gy),
        ((0.0, 0.0, l), bz),
    ] {
        chart
            .draw_series(LineSeries::new([(0.0, 0.0, 0.0), end], c.stroke_width(2)))
            .map_err(err("frame"))?;
    }
    chart
        .draw_series(LineSeries::new(pts.clone(), BLACK.stroke_width(2)))
        .map_err(err("path"))?;
    chart
        .draw_series(pts.iter().map(|&p| Circle::new(p, 3, BLACK.filled())))
        .map_err(err("markers"))?;
    if let Some(&p0) = pts.first() {
        chart
            .draw_series([Circle::new(p0, 8, RGBColor(255, 127, 14).filled())])
            .map_err(err("start"))?;
    }
    root.present().map_err(err("write"))?;
    Ok(())
}
