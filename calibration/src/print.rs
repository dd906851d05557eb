//! Printable images of the targets: a calibration board (the exact layout the detector and the
//! renderer use, ChArUco markers from OpenCV's dictionary) and a single fiducial marker.
//!
//! Print at 100 % scale; the size on paper is the image size at the given `px_per_mm`, but
//! printers scale: measure a square (or the marker) on the print and give that to
//! `vs-calibrate` and camera.toml.

use camera_adapter::render::board::Board;
use opencv::aruco;
use opencv::core::{self, Mat, Scalar};
use opencv::prelude::*;

use crate::CalibError;
use camera_adapter::detector::aruco::Dictionary;

/// Largest printable image side (pixels): A0 at 600 dpi is ~28 000.
pub const MAX_SIDE_PX: f64 = 30_000.0;

fn check_size(w: f64, h: f64) -> Result<(), CalibError> {
    if !(w >= 16.0 && h >= 16.0 && w <= MAX_SIDE_PX && h <= MAX_SIDE_PX) {
        return Err(CalibError::BadOption {
            option: "--px-per-mm",
            value: format!("(an image of {w:.0}x{h:.0} px)"),
            allowed: "an image side in [16, 30000] px",
        });
    }
    Ok(())
}

/// The board with its white margin, `px_per_mm` pixels per millimetre, black on white.
pub fn board_image(board: &Board, px_per_mm: f64) -> Result<Mat, CalibError> {
    let ppm = px_per_mm * 1e3;
    let (bw, bh) = (
        board.cols as f64 * board.square_m,
        board.rows as f64 * board.square_m,
    );
    let (w, h) = (
        ((bw + 2.0 * board.margin_m) * ppm).round(),
        ((bh + 2.0 * board.margin_m) * ppm).round(),
    );
    check_size(w, h)?;
    let mut square_marker = vec![None; board.cols * board.rows];
    for (i, m) in board.markers.iter().enumerate() {
        let c = m.corners_m.iter().sum::<nalgebra::Vector2<f64>>() / 4.0;
        let (sx, sy) = (
            (c.x / board.square_m).floor(),
            (c.y / board.square_m).floor(),
        );
        if sx >= 0.0 && sy >= 0.0 && (sx as usize) < board.cols && (sy as usize) < board.rows {
            square_marker[sy as usize * board.cols + sx as usize] = Some(i);
        }
    }
    let mut img =
        Mat::new_rows_cols_with_default(h as i32, w as i32, core::CV_8UC1, Scalar::all(255.0))?;
    for v in 0..h as i32 {
        let y = (f64::from(v) + 0.5) / ppm - board.margin_m;
        for u in 0..w as i32 {
            let x = (f64::from(u) + 0.5) / ppm - board.margin_m;
            if x < 0.0 || y < 0.0 || x >= bw || y >= bh {
                continue;
            }
            let (sx, sy) = (
                ((x / board.square_m) as usize).min(board.cols - 1),
                ((y / board.square_m) as usize).min(board.rows - 1),
            );
            let sq = sy * board.cols + sx;
            let black = if board.black_squares[sq] {
                true
            } else if let Some(mi) = square_marker[sq] {
                let m = &board.markers[mi];
                // Markers are axis-aligned squares in the board frame (OpenCV's layout).
                let (x0, y0) = (m.corners_m[0].x, m.corners_m[0].y);
                let side_x = m.corners_m[1].x - x0;
                let side_y = m.corners_m[3].y - y0;
                let (a, b) = ((x - x0) / side_x, (y - y0) / side_y);
                if (0.0..1.0).contains(&a) && (0.0..1.0).contains(&b) {
                    let n = m.cells;
                    let cell = ((b * n as f64) as usize).min(n - 1) * n
                        + ((a * n as f64) as usize).min(n - 1);
                    m.black[cell]
                } else {
                    false
                }
            } else {
                false
            };
            if black {
                *img.at_2d_mut::<u8>(v, u)? = 0;
            }
        }
    }
    Ok(img)
}

/// Marker `id` of `dictionary`, `side_mm` wide at `px_per_mm`, with a white quiet zone of a
/// quarter side around it.
pub fn marker_image(
    dictionary: Dictionary,
    id: i32,
    side_mm: f64,
    px_per_mm: f64,
) -> Result<Mat, CalibError> {
    let dict = dictionary.opencv()?;
    if !u32::try_from(id).is_ok_and(|i| i < dictionary.len()) {
        return Err(CalibError::BadOption {
            option: "--id",
            value: id.to_string(),
            allowed: "an id of the dictionary (0 up to its size − 1)",
        });
    }
    let side = (side_mm * px_per_mm).round();
    check_size(side * 1.5, side * 1.5)?;
    let mut marker = Mat::default();
    aruco::draw_marker(&dict, id, side as i32, &mut marker, 1)?;
    let pad = (side / 4.0).round() as i32;
    let mut out = Mat::default();
    core::copy_make_border(
        &marker,
        &mut out,
        pad,
        pad,
        pad,
        pad,
        core::BORDER_CONSTANT,
        Scalar::all(255.0),
    )?;
    Ok(out)
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;
    use crate::board::{BoardDetector, BoardKind, BoardSpec};

    fn aruco_4x4_50() -> Dictionary {
        Dictionary::from_name("aruco_4x4_50").unwrap()
    }

    #[test]
    fn printed_boards_are_found_whole_by_the_detector() {
        for kind in [
            BoardKind::Chessboard,
            BoardKind::Charuco {
                dictionary: aruco_4x4_50(),
                marker_m: 0.022,
            },
        ] {
            let det = BoardDetector::new(BoardSpec {
                kind,
                cols: 10,
                rows: 7,
                square_m: 0.03,
            })
            .unwrap();
            let img = board_image(&det.render_board(0.015).unwrap(), 3.0).unwrap();
            assert_eq!((img.cols(), img.rows()), (990, 720));
            let found = det.find(&img).unwrap().unwrap();
            assert_eq!(found.ids.len(), 54, "{kind:?}");
            // Inner corner 0 at (30 + 15) mm · 3 px/mm = 135 px (pixel centres at integers).
            let p = found.image_px[found.ids.iter().position(|&i| i == 0).unwrap()];
            assert!(
                (p.x - 134.5).abs() < 0.5 && (p.y - 134.5).abs() < 0.5,
                "{kind:?} {p}"
            );
        }
    }

    #[test]
    fn a_printed_marker_has_its_quiet_zone_and_bad_ids_are_refused() {
        let m = marker_image(Dictionary::APRILTAG_36H11, 0, 100.0, 2.0).unwrap();
        assert_eq!((m.cols(), m.rows()), (300, 300));
        assert_eq!(*m.at_2d::<u8>(10, 10).unwrap(), 255);
        assert_eq!(*m.at_2d::<u8>(55, 55).unwrap(), 0, "the black border");
        assert!(matches!(
            marker_image(aruco_4x4_50(), 50, 100.0, 2.0),
            Err(CalibError::BadOption { option: "--id", .. })
        ));
    }
}
