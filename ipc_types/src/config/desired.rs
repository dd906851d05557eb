//! Desired features (normalized image coordinates): given inline (`desired_features`) or in a
//! file (`desired_file`, as `vs-camera teach` writes it, relative to the configuration's
//! directory), never both. Read by the controller (top level) and the camera (`[detector]`).

use std::ops::RangeInclusive;
use std::path::{Path, PathBuf};

use serde::Deserialize;

use super::{Check, ConfigError, load};

/// The desired-features file (`vs-camera teach` output; comments carry the rest).
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DesiredFile {
    pub desired_features: Vec<[f64; 2]>,
}

/// A path from a config file, relative to that file's directory.
pub fn relative_to(config: &Path, p: &str) -> PathBuf {
    let p = Path::new(p);
    if p.is_absolute() {
        p.to_path_buf()
    } else {
        config.parent().unwrap_or(Path::new(".")).join(p)
    }
}

/// Validated desired features and the key (or file) they came from, for later errors.
#[derive(Debug, Clone, PartialEq)]
pub struct Desired {
    pub key: String,
    pub points: Vec<[f64; 2]>,
}

/// The desired features of the keys `{section}desired_features` / `{section}desired_file`
/// (`section` is `""` or e.g. `"detector."`) of the configuration at `path`: `None` when
/// neither is given. Each point must be finite and their number in `count`.
pub fn desired_features(
    check: &Check,
    path: &Path,
    section: &str,
    inline: Option<&[[f64; 2]]>,
    file: Option<&str>,
    count: RangeInclusive<usize>,
) -> Result<Option<Desired>, ConfigError> {
    let inline_key = format!("{section}desired_features");
    let file_key = format!("{section}desired_file");
    let (key, points) = match (inline, file) {
        (None, None) => return Ok(None),
        (Some(_), Some(_)) => {
            return Err(check.invalid(
                &file_key,
                &format!("given together with {inline_key}"),
                &format!("one of {inline_key} and {file_key}"),
            ));
        }
        (Some(f), None) => (inline_key, f.to_vec()),
        (None, Some(file)) => {
            let p = relative_to(path, file);
            let d: DesiredFile = load(&p).map_err(|e| {
                check.invalid(&file_key, &e, "a readable TOML file with desired_features")
            })?;
            (
                format!("{file_key} {}: desired_features", p.display()),
                d.desired_features,
            )
        }
    };
    let n = points.len();
    if !count.contains(&n) {
        let allowed = if count.start() == count.end() {
            format!("exactly {} points", count.start())
        } else {
            format!("{} to {} points", count.start(), count.end())
        };
        return Err(check.invalid(&key, &format!("{n} points"), &allowed));
    }
    for (i, p) in points.iter().enumerate() {
        check.finite(&format!("{key}[{i}]"), p)?;
    }
    Ok(Some(Desired { key, points }))
}

#[cfg(test)]
mod tests {
    use super::*;

    const FOUR: [[f64; 2]; 4] = [[-0.3, -0.2], [0.3, -0.2], [0.3, 0.2], [-0.3, 0.2]];

    #[test]
    fn inline_or_file_never_both_and_errors_name_the_key() {
        let dir = std::env::temp_dir().join(format!("vs-desired-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let cfg = dir.join("camera.toml");
        let c = Check::new(&cfg);
        let get = |inline: Option<&[[f64; 2]]>, file: Option<&str>, n| {
            desired_features(&c, &cfg, "detector.", inline, file, n)
        };
        assert_eq!(get(None, None, 4..=4).unwrap(), None);
        let d = get(Some(&FOUR), None, 4..=4).unwrap().unwrap();
        assert_eq!(
            (d.key.as_str(), d.points.len()),
            ("detector.desired_features", 4)
        );
        let e = get(Some(&FOUR), Some("d.toml"), 4..=4)
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("camera.toml") && e.contains("`detector.desired_file`"),
            "{e}"
        );
        // Relative to the configuration's directory.
        std::fs::write(
            dir.join("d.toml"),
            "# taught\ndesired_features = [[0.0, 0.0]]\n",
        )
        .unwrap();
        let e = get(None, Some("d.toml"), 4..=16).unwrap_err().to_string();
        assert!(
            e.contains("detector.desired_file") && e.contains("4 to 16 points"),
            "{e}"
        );
        let e = get(Some(&FOUR[..3]), None, 4..=4).unwrap_err().to_string();
        assert!(e.contains("exactly 4 points"), "{e}");
        let e = get(Some(&[[0.0, f64::NAN]; 4]), None, 4..=4)
            .unwrap_err()
            .to_string();
        assert!(e.contains("`detector.desired_features[0][1]`"), "{e}");
        std::fs::write(dir.join("d.toml"), "desired = []\n").unwrap();
        let e = get(None, Some("d.toml"), 4..=4).unwrap_err().to_string();
        assert!(
            e.contains("detector.desired_file") && e.contains("desired"),
            "{e}"
        );
        let e = get(None, Some("missing.toml"), 4..=4)
            .unwrap_err()
            .to_string();
        assert!(e.contains("missing.toml"), "{e}");
        std::fs::remove_dir_all(&dir).ok();
    }
}
