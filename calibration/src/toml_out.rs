//! Writing results into the project's config files in their own format: camera.toml's
//! `[intrinsics]`/`[distortion]` and robot.toml's `[hand_eye]`.
//!
//! An existing file keeps everything else (other sections, comments); a section it has is
//! replaced in place, one it lacks is appended; a missing file is created with just the
//! sections. The result is parsed back with the daemons' own types before it is written.

use std::path::Path;

use ipc_types::config::{Check, HandEyeSection};
use nalgebra::Rotation3;
use servo::camera::{Distortion, Intrinsics};

use crate::CalibError;

/// camera.toml's `[intrinsics]` and `[distortion]` sections.
pub fn camera_sections(i: &Intrinsics, d: &Distortion) -> [(&'static str, String); 2] {
    [
        (
            "intrinsics",
            format!(
                "[intrinsics]                # eq 13 (pixels)\n\
                 kx = {:.3}\nky = {:.3}\nu0 = {:.3}\nv0 = {:.3}\nwidth = {}\nheight = {}\n",
                i.kx, i.ky, i.u0, i.v0, i.width, i.height
            ),
        ),
        (
            "distortion",
            format!(
                "[distortion]                # eq 14 (Brown: k1 k2 radial, p1 p2 tangential)\n\
                 k1 = {:.6}\nk2 = {:.6}\np1 = {:.6}\np2 = {:.6}\n",
                d.k1, d.k2, d.p1, d.p2
            ),
        ),
    ]
}

/// robot.toml's `[hand_eye]` section: M_ex's rotation block (row-major) and translation (mm).
pub fn hand_eye_section(
    rotation: &Rotation3<f64>,
    translation_mm: [f64; 3],
    orthonormal_tolerance: f64,
) -> (&'static str, String) {
    let m = rotation.matrix();
    let row = |r: usize| {
        format!(
            "  [{:.6}, {:.6}, {:.6}],\n",
            m[(r, 0)],
            m[(r, 1)],
            m[(r, 2)]
        )
    };
    (
        "hand_eye",
        format!(
            "[hand_eye]                  # calibrated M_ex (eq 15): camera frame in the end-effector frame\n\
             rotation = [\n{}{}{}]\n\
             translation_mm = [{:.3}, {:.3}, {:.3}]\n\
             orthonormal_tolerance = {orthonormal_tolerance}       # (0, 1]: Frobenius distance to the nearest rotation\n",
            row(0),
            row(1),
            row(2),
            translation_mm[0],
            translation_mm[1],
            translation_mm[2],
        ),
    )
}

/// Whether `line` is the header of table `name` (`[name]`, optionally followed by a comment).
fn is_header(line: &str, name: &str) -> bool {
    line.strip_prefix('[')
        .and_then(|r| r.strip_prefix(name))
        .and_then(|r| r.strip_prefix(']'))
        .is_some_and(|rest| {
            let rest = rest.trim_start();
            rest.is_empty() || rest.starts_with('#')
        })
}

/// A table or array-of-tables header at the start of a line (indented lines are array rows).
fn is_any_header(line: &str) -> bool {
    line.starts_with('[')
}

/// `text` with each `(name, section)` replacing table `name`, or appended if absent.
pub fn replace_sections(text: &str, sections: &[(&str, String)]) -> String {
    let mut lines: Vec<String> = text.lines().map(str::to_owned).collect();
    for (name, section) in sections {
        let new: Vec<String> = section.lines().map(str::to_owned).collect();
        if let Some(start) = lines.iter().position(|l| is_header(l, name)) {
            let next = lines[start + 1..]
                .iter()
                .position(|l| is_any_header(l))
                .map_or(lines.len(), |p| start + 1 + p);
            // Blank and comment lines right before the next header belong to it.
            let mut end = next;
            while end > start + 1 {
                let l = lines[end - 1].trim();
                if l.is_empty() || l.starts_with('#') {
                    end -= 1;
                } else {
                    break;
                }
            }
            lines.splice(start..end, new);
        } else {
            if lines.last().is_some_and(|l| !l.trim().is_empty()) {
                lines.push(String::new());
            }
            lines.extend(new);
        }
    }
    let mut out = lines.join("\n");
    out.push('\n');
    out
}

fn read_existing(path: &Path) -> Result<String, CalibError> {
    match std::fs::read_to_string(path) {
        Ok(t) => Ok(t),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(String::new()),
        Err(e) => Err(CalibError::File {
            file: path.display().to_string(),
            reason: format!("cannot read: {e}"),
        }),
    }
}

fn write(path: &Path, text: &str) -> Result<(), CalibError> {
    std::fs::write(path, text).map_err(|e| CalibError::File {
        file: path.display().to_string(),
        reason: format!("cannot write: {e}"),
    })
}

fn parse_back(path: &Path, text: &str) -> Result<toml::Table, CalibError> {
    toml::from_str(text).map_err(|e| CalibError::File {
        file: path.display().to_string(),
        reason: format!("would not be valid TOML after the update: {e}"),
    })
}

#[derive(serde::Deserialize)]
struct CameraSections {
    intrinsics: Intrinsics,
    distortion: Distortion,
}

/// Writes `[intrinsics]`/`[distortion]` into `path` (see the module docs).
pub fn write_camera(path: &Path, i: &Intrinsics, d: &Distortion) -> Result<(), CalibError> {
    let old = read_existing(path)?;
    let text = replace_sections(&old, &camera_sections(i, d));
    let table = parse_back(path, &text)?;
    let back: CameraSections = table.try_into().map_err(|e| CalibError::File {
        file: path.display().to_string(),
        reason: format!("the written sections do not read back: {e}"),
    })?;
    if (back.intrinsics.kx - i.kx).abs() > 1e-3 || (back.distortion.k1 - d.k1).abs() > 1e-6 {
        return Err(CalibError::File {
            file: path.display().to_string(),
            reason: "the written sections read back different values".to_owned(),
        });
    }
    write(path, &text)
}

/// Writes `[hand_eye]` into `path`, keeping its `orthonormal_tolerance` (0.1 if it has none);
/// the section is validated as vs-robot validates it.
pub fn write_hand_eye(
    path: &Path,
    rotation: &Rotation3<f64>,
    translation_mm: [f64; 3],
) -> Result<(), CalibError> {
    let old = read_existing(path)?;
    let tolerance = parse_back(path, &old)?
        .get("hand_eye")
        .and_then(|h| h.get("orthonormal_tolerance"))
        .and_then(toml::Value::as_float)
        .unwrap_or(0.1);
    let text = replace_sections(
        &old,
        &[hand_eye_section(rotation, translation_mm, tolerance)],
    );
    let table = parse_back(path, &text)?;
    let section: HandEyeSection = table
        .get("hand_eye")
        .cloned()
        .ok_or(CalibError::OpenCvLayout("no [hand_eye] after writing it"))?
        .try_into()
        .map_err(|e| CalibError::File {
            file: path.display().to_string(),
            reason: format!("the written [hand_eye] does not read back: {e}"),
        })?;
    section.validate(&Check::new(path), "hand_eye")?;
    write(path, &text)
}

#[cfg(test)]
mod tests {
    use super::*;

    const CAMERA: &str = "source = \"files\"\n\n[intrinsics]                # eq 13 (pixels)\nkx = 1.0\nky = 2.0\n# a comment inside\nu0 = 3.0\nv0 = 4.0\nwidth = 10\nheight = 8\n\n# the next section's comment\n[sim_points.hand_eye]\nrotation = [\n  [1.0, 0.0, 0.0],\n  [0.0, 1.0, 0.0],\n  [0.0, 0.0, 1.0],\n]\n";

    #[test]
    fn a_section_is_replaced_in_place_and_a_missing_one_appended() {
        let out = replace_sections(
            CAMERA,
            &camera_sections(&Intrinsics::PAPER, &Distortion::PAPER),
        );
        let t: toml::Table = toml::from_str(&out).unwrap();
        assert_eq!(t["intrinsics"]["kx"].as_float(), Some(1896.56));
        assert_eq!(t["distortion"]["p2"].as_float(), Some(-0.002901));
        assert_eq!(t["source"].as_str(), Some("files"));
        assert!(t["sim_points"]["hand_eye"]["rotation"].is_array());
        assert!(!out.contains("a comment inside"));
        assert!(out.contains("# the next section's comment\n[sim_points.hand_eye]"));
        // [intrinsics] stays where it was: before the other section; [distortion] at the end.
        let (a, b, c) = (
            out.find("[intrinsics]").unwrap(),
            out.find("[sim_points").unwrap(),
            out.find("[distortion]").unwrap(),
        );
        assert!(a < b && b < c, "{out}");
        // Replacing again changes nothing.
        let again = replace_sections(
            &out,
            &camera_sections(&Intrinsics::PAPER, &Distortion::PAPER),
        );
        assert_eq!(again, out);
        // Array rows (indented `[`) are not headers.
        assert!(!is_any_header("  [1.0, 0.0, 0.0],"));
        assert!(is_header("[hand_eye]   # x", "hand_eye"));
        assert!(!is_header("[hand_eye_x]", "hand_eye"));
    }

    #[test]
    fn the_shipped_robot_toml_takes_a_hand_eye_section_that_vs_robot_accepts() {
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../config/robot.toml");
        let old = std::fs::read_to_string(&path).unwrap();
        let r = Rotation3::from_euler_angles(0.1, -0.2, 1.5);
        let out = replace_sections(&old, &[hand_eye_section(&r, [1.0, -2.0, 150.0], 0.1)]);
        let t: toml::Table = toml::from_str(&out).unwrap();
        let s: HandEyeSection = t["hand_eye"].clone().try_into().unwrap();
        let he = s
            .validate(&Check::new(Path::new("robot.toml")), "hand_eye")
            .unwrap();
        assert!(he.m_ex.rotation.angle_to(&r.into()) < 1e-5);
        assert!((he.m_ex.translation.vector.z - 0.150).abs() < 1e-9);
        // Everything else is untouched.
        assert_eq!(
            t["safety"],
            toml::from_str::<toml::Table>(&old).unwrap()["safety"]
        );
        assert_eq!(out.lines().count(), old.lines().count());
    }
}
