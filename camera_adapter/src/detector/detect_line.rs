//! The output of `vs-camera detect`: one JSON line per image, written and read (by the
//! tests) with [`DetectLine`].

use std::path::Path;

use serde::{Deserialize, Serialize};

use super::{Detection, Status, V2};

/// One image's detection: corners in the detector's default order, `null` where a corner was
/// not found.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DetectLine {
    pub file: String,
    pub status: LineStatus,
    /// Distorted pixel coordinates `[u, v]`.
    pub corners_px: [Option<[f64; 2]>; 4],
    /// Undistorted normalized coordinates `[x, y]`.
    pub normalized: [Option<[f64; 2]>; 4],
}

/// [`Status`] as written: `"ok"`, `"partial"`, `"lost"`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum LineStatus {
    Ok,
    Partial,
    Lost,
}

impl DetectLine {
    pub fn new(file: &Path, det: &Detection) -> Self {
        let point = |p: V2, valid: bool| {
            (valid && p.x.is_finite() && p.y.is_finite()).then_some([p.x, p.y])
        };
        Self {
            file: file.display().to_string(),
            status: match det.status {
                Status::Ok => LineStatus::Ok,
                Status::Partial => LineStatus::Partial,
                Status::Lost => LineStatus::Lost,
            },
            corners_px: std::array::from_fn(|i| point(det.corners_px[i], det.valid[i])),
            normalized: std::array::from_fn(|i| point(det.normalized[i], det.valid[i])),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::super::SearchMode;
    use super::*;

    #[test]
    fn a_line_has_the_documented_form_and_reads_back() {
        let mut det = Detection::lost(SearchMode::FullFrame);
        det.status = Status::Partial;
        det.corners_px[1] = V2::new(812.5, 600.25);
        det.normalized[1] = V2::new(-0.1, 0.2);
        det.valid[1] = true;
        det.corners_px[2] = V2::new(1.0, 2.0);
        let line = DetectLine::new(Path::new("a/b.png"), &det);
        let text = serde_json::to_string(&line).unwrap();
        let v: serde_json::Value = serde_json::from_str(&text).unwrap();
        assert_eq!(v["file"], "a/b.png");
        assert_eq!(v["status"], "partial");
        assert_eq!(v["corners_px"][1][0], 812.5);
        assert_eq!(v["normalized"][1][1], 0.2);
        assert!(v["corners_px"][0].is_null());
        assert!(v["corners_px"][2].is_null(), "not valid: null");
        assert_eq!(serde_json::from_str::<DetectLine>(&text).unwrap(), line);
    }
}
