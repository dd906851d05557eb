//! `vs-controller law`: one JSON request on stdin → one JSON response on stdout.
//! Bad input: exit code 2, one line on stderr, nothing on stdout.

use std::io::Read;
use std::process::ExitCode;

use anyhow::{Context, Result};
use controller::config::MonitorSpec;
use controller::law_reply::LawReply;
use ipc_types::config::Check;
use nalgebra::Vector3;
use serde::Deserialize;
use servo::law::DEFAULT_MAX_CONDITION;
use servo::monitor;
use servo::two_half_d::DesiredPlane;
use servo::{Depths, Features, InteractionChoice, Law, LawInput, LawKind, TranslationTerm};
use std::path::Path;

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct Request {
    /// Absent: the shipped default law.
    #[serde(default = "shipped")]
    law: LawKind,
    translation_term: Option<TranslationTerm>,
    #[serde(default)]
    interaction: InteractionChoice,
    lambda: f64,
    monitor: Option<MonitorSpec>,
    features: Vec<[f64; 2]>,
    desired: Vec<[f64; 2]>,
    depths: Vec<f64>,
    desired_depths: Option<Vec<f64>>,
    max_condition: Option<f64>,
    /// `two-half-d`: the target plane in the desired camera frame (default: fronto-parallel
    /// at 0.6 m).
    plane_normal: Option<[f64; 3]>,
    plane_distance_m: Option<f64>,
}

fn shipped() -> LawKind {
    LawKind::SHIPPED
}

pub fn main() -> ExitCode {
    match respond() {
        Ok(json) => {
            println!("{json}");
            ExitCode::SUCCESS
        }
        Err(e) => {
            eprintln!("vs-controller law: {e:#}");
            ExitCode::from(2)
        }
    }
}

fn respond() -> Result<String> {
    let mut text = String::new();
    std::io::stdin()
        .read_to_string(&mut text)
        .context("reading stdin")?;
    let req: Request = serde_json::from_str(&text).context("invalid request")?;
    if req.law == LawKind::Traditional && req.translation_term.is_some() {
        anyhow::bail!("`translation_term` applies to the rotational-compensation law only");
    }
    if !(req.lambda.is_finite() && req.lambda > 0.0) {
        anyhow::bail!("`lambda` = {} must be positive and finite", req.lambda);
    }
    let plane = DesiredPlane {
        normal: req.plane_normal.map_or(Vector3::z(), Vector3::from),
        distance_m: req
            .plane_distance_m
            .unwrap_or(DesiredPlane::default().distance_m),
    };
    let law = Law {
        kind: req.law,
        translation_term: req.translation_term.unwrap_or_default(),
        interaction: req.interaction,
        max_condition: req.max_condition.unwrap_or(DEFAULT_MAX_CONDITION),
        plane,
    };
    if req.law == LawKind::TwoHalfD {
        plane.validate().context("invalid plane")?;
    }
    let check = Check::new(Path::new("stdin"));
    let monitor = req
        .monitor
        .map(|m| m.monitor(&check, "monitor"))
        .transpose()
        .context("invalid `monitor`")?;
    let features = Features::from_slice(&req.features)?;
    let desired = Features::from_iter_checked(
        "desired",
        req.desired
            .iter()
            .map(|p| nalgebra::Vector2::new(p[0], p[1])),
    )?;
    let depths = Depths::from_slice("depths", &req.depths)?;
    let desired_depths = req
        .desired_depths
        .as_deref()
        .map(|z| Depths::from_slice("desired_depths", z))
        .transpose()?;
    let input = LawInput {
        features: &features,
        desired: &desired,
        depths: &depths,
        desired_depths: desired_depths.as_ref(),
    };
    let unit = law.unit_command(&input)?;
    let m = monitor::apply(monitor.as_ref(), req.lambda, &unit.per_unit_gain)?;
    let t = m.command.translation;
    let r = m.command.rotation;
    let resp = LawReply {
        translation_m: [t.x, t.y, t.z],
        rotation_rad: [r.x, r.y, r.z],
        k: m.k,
        lambda_used: m.lambda,
    };
    Ok(serde_json::to_string(&resp)?)
}
