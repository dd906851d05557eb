//! The answer of `vs-controller law` (one JSON object on stdout), written by the binary and
//! read by its tests with [`LawReply`].

use serde::{Deserialize, Serialize};

/// One monitored command for the request's features.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LawReply {
    /// Camera-frame translation increment (m).
    pub translation_m: [f64; 3],
    /// Camera-frame rotation increment as a rotation vector (rad).
    pub rotation_rad: [f64; 3],
    /// Eq 11's `k` at the requested gain (0 without a monitor).
    pub k: f64,
    /// The gain used (eq 12).
    pub lambda_used: f64,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_reply_has_the_documented_fields_and_reads_back() {
        let r = LawReply {
            translation_m: [0.01, -0.02, 0.03],
            rotation_rad: [0.0, 0.001, -0.087],
            k: 5.6,
            lambda_used: 0.107,
        };
        let text = serde_json::to_string(&r).unwrap();
        let v: serde_json::Value = serde_json::from_str(&text).unwrap();
        assert_eq!(v["lambda_used"], 0.107);
        assert_eq!(v["rotation_rad"][2], -0.087);
        assert_eq!(serde_json::from_str::<LawReply>(&text).unwrap(), r);
    }
}
