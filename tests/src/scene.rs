//! The simulated scene as the shipped configs describe it, for the integration tests and
//! `cargo xtask demo`: the desired end-effector pose, the sim camera's true hand-eye, robot
//! states as poses, and a start turned about the desired camera's optical axis.

use ipc_types::RobotState;
use nalgebra::{
    Isometry3, Matrix3, Point3, Quaternion, Rotation3, Translation3, UnitQuaternion, Vector3,
};

use crate::procs::set;

/// The scenario's desired end-effector orientation (roll, pitch, yaw; config/scenario.toml).
pub const DESIRED_EE_RPY_DEG: [f64; 3] = [-178.3726, -0.7389, 90.6829];

/// controller.toml's desired features (the paper's Table I).
pub use servo::sim::TABLE_I;

/// The compact target of a turned start: a 0.2 × 0.14 m quadrilateral (corners in the
/// desired camera's x, y) at [`COMPACT_DEPTH_M`] in front of it. Table I fills the image and
/// cannot turn in place; this one stays in view all the way round.
pub const COMPACT_CORNERS_M: [(f64, f64); 4] =
    [(-0.1, -0.07), (0.1, -0.07), (0.1, 0.07), (-0.1, 0.07)];
pub const COMPACT_DEPTH_M: f64 = 0.6;

/// A config the scene cannot be read from.
#[derive(Debug, thiserror::Error)]
#[error("{0}")]
pub struct SceneError(String);

/// The desired end-effector pose ([`crate::DESIRED_EE_M`], [`DESIRED_EE_RPY_DEG`]).
pub fn desired_ee() -> Isometry3<f64> {
    let [r, p, y] = DESIRED_EE_RPY_DEG.map(f64::to_radians);
    Isometry3::from_parts(
        Translation3::from(Vector3::from(crate::DESIRED_EE_M)),
        UnitQuaternion::from_euler_angles(r, p, y),
    )
}

/// The end-effector pose a RobotState reports.
pub fn state_pose(s: &RobotState) -> Isometry3<f64> {
    let [x, y, z, w] = s.rotation_xyzw;
    Isometry3::from_parts(
        Translation3::from(Vector3::from(s.translation_m)),
        UnitQuaternion::from_quaternion(Quaternion::new(w, x, y, z)),
    )
}

fn floats(v: Option<&toml::Value>, what: &str) -> Result<Vec<f64>, SceneError> {
    v.and_then(toml::Value::as_array)
        .and_then(|a| {
            a.iter()
                .map(toml::Value::as_float)
                .collect::<Option<Vec<_>>>()
        })
        .ok_or_else(|| SceneError(format!("{what}: not an array of floats")))
}

/// The TRUE hand-eye transform of a sim camera config (`[sim_points.hand_eye]`).
pub fn true_hand_eye(camera: &toml::Table) -> Result<Isometry3<f64>, SceneError> {
    const KEY: &str = "sim_points.hand_eye";
    let he = camera
        .get("sim_points")
        .and_then(|s| s.get("hand_eye"))
        .and_then(toml::Value::as_table)
        .ok_or_else(|| SceneError(format!("no [{KEY}]")))?;
    let t = floats(he.get("translation_mm"), &format!("{KEY}.translation_mm"))?;
    let rows = he
        .get("rotation")
        .and_then(toml::Value::as_array)
        .map(|rows| {
            rows.iter()
                .map(|r| floats(Some(r), &format!("{KEY}.rotation")))
                .collect::<Result<Vec<_>, _>>()
        })
        .transpose()?
        .unwrap_or_default();
    if t.len() != 3 || rows.len() != 3 || rows.iter().any(|r| r.len() != 3) {
        return Err(SceneError(format!(
            "[{KEY}]: translation_mm needs 3 values and rotation 3 rows of 3"
        )));
    }
    let r = Rotation3::from_matrix(&Matrix3::from_fn(|i, j| rows[i][j]));
    Ok(Isometry3::from_parts(
        Translation3::new(t[0] * 1e-3, t[1] * 1e-3, t[2] * 1e-3),
        UnitQuaternion::from_rotation_matrix(&r),
    ))
}

/// Sets robot.toml's `[sim]` start to an end-effector pose.
pub fn set_start(robot: &mut toml::Table, start: &Isometry3<f64>) {
    let (r, p, y) = start.rotation.euler_angles();
    let t = start.translation.vector * 1e3;
    let array = |v: [f64; 3]| toml::Value::Array(v.iter().map(|&x| x.into()).collect());
    set(
        robot,
        "sim",
        "initial_translation_mm",
        array([t.x, t.y, t.z]),
    );
    set(
        robot,
        "sim",
        "initial_rpy_deg",
        array([r, p, y].map(f64::to_degrees)),
    );
}

/// A start turned `roll_rad` about the desired camera's optical axis, on the compact target
/// ([`COMPACT_CORNERS_M`]): the sim camera's target points, the controller's desired features
/// (the target's view from the desired camera) and the sim robot's start are set. `desired_ee`:
/// the desired end-effector pose. At 180° every corner must travel half a turn: only a marker
/// (or `sim-points`) keeps each corner's identity on the way.
pub fn turned_start(
    camera: &mut toml::Table,
    controller: &mut toml::Table,
    robot: &mut toml::Table,
    desired_ee: &Isometry3<f64>,
    roll_rad: f64,
) -> Result<(), SceneError> {
    let m_ex = true_hand_eye(camera)?;
    let desired_camera = desired_ee * m_ex;
    let targets: Vec<toml::Value> = COMPACT_CORNERS_M
        .iter()
        .map(|&(x, y)| {
            let p = desired_camera * Point3::new(x, y, COMPACT_DEPTH_M);
            toml::Value::Array(vec![p.x.into(), p.y.into(), p.z.into()])
        })
        .collect();
    set(
        camera,
        "sim_points",
        "target_points_m",
        toml::Value::Array(targets),
    );
    let desired: Vec<toml::Value> = COMPACT_CORNERS_M
        .iter()
        .map(|&(x, y)| {
            toml::Value::Array(vec![
                (x / COMPACT_DEPTH_M).into(),
                (y / COMPACT_DEPTH_M).into(),
            ])
        })
        .collect();
    set(
        controller,
        "",
        "desired_features",
        toml::Value::Array(desired),
    );
    let turn = Isometry3::rotation(Vector3::z() * roll_rad);
    set_start(robot, &(desired_camera * turn * m_ex.inverse()));
    Ok(())
}
