//! The output of `vs-camera detect`: one JSON line per image, written and read (by the
//! tests) with [`DetectLine`].

use std::path::Path;

use serde::{Deserialize, Serialize};

use super::{Features, Status, V2};

/// One image's detection: corners in the detector's default order (markers: `marker_ids`
/// order, each marker's TL, TR, BR, BL), `null` where a corner was not found.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DetectLine {
    pub file: String,
    pub status: LineStatus,
    /// Distorted pixel coordinates `[u, v]`.
    pub corners_px: Vec<Option<[f64; 2]>>,
    /// Undistorted normalized coordinates `[x, y]`.
    pub normalized: Vec<Option<[f64; 2]>>,
    /// `kind = "aruco"`: the configured marker ids found, in `marker_ids` order (absent for
    /// the rectangle).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub ids: Option<Vec<u32>>,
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
    pub fn new(file: &Path, det: &Features) -> Self {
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
            corners_px: (0..det.point_count)
                .map(|i| point(det.corners_px[i], det.valid[i]))
                .collect(),
            normalized: (0..det.point_count)
                .map(|i| point(det.normalized[i], det.valid[i]))
                .collect(),
            ids: det.markers.map(|m| m.found_ids().collect()),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::super::{MarkerIds, SearchMode};
    use super::*;

    #[test]
    fn a_line_has_the_documented_form_and_reads_back() {
        let mut det = Features::lost(4, SearchMode::FullFrame);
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
        assert!(v.get("ids").is_none(), "the rectangle has no ids");
        assert_eq!(serde_json::from_str::<DetectLine>(&text).unwrap(), line);
    }

    #[test]
    fn a_marker_line_has_its_points_and_the_ids_found() {
        let mut det = Features::lost(8, SearchMode::FullFrame);
        det.markers = Some(MarkerIds {
            ids: [5, 9, 0, 0],
            found: [false, true, false, false],
            count: 2,
        });
        det.corners_px[4] = V2::new(1.0, 2.0);
        det.valid[4] = true;
        let v = serde_json::to_value(DetectLine::new(Path::new("m.png"), &det)).unwrap();
        assert_eq!(v["ids"], serde_json::json!([9]));
        assert_eq!(v["corners_px"].as_array().unwrap().len(), 8);
        assert_eq!(v["corners_px"][4][1], 2.0);
    }
}
