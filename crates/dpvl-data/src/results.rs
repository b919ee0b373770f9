//! BOP-challenge results files: CSV with the header `scene_id,im_id,obj_id,score,R,t,time`,
//! R as 9 space-separated row-major values, t as 3 values in mm, time in seconds.

use crate::error::{DataError, Result};
use dpvl_geometry::Pose;
use std::path::Path;

pub const HEADER: &str = "scene_id,im_id,obj_id,score,R,t,time";

/// How far from orthonormal a stored R may be: BOP files round it, and LM-O's own ground
/// truth is off by up to 0.002.
pub const ROTATION_TOLERANCE: f64 = 1e-2;

/// The farthest a pose's translation may be, in millimetres: beyond about a light-year the
/// errors overflow to infinity and would score as no estimate at all.
pub const MAX_TRANSLATION_MM: f64 = 1e12;

/// One estimate.
#[derive(Clone, Debug, PartialEq)]
pub struct BopResult {
    pub scene_id: u32,
    pub im_id: u32,
    pub obj_id: u32,
    pub score: f64,
    pub pose: Pose,
    /// Seconds for the whole image; BOP uses -1 for unknown.
    pub time: f64,
}

fn floats<const N: usize>(s: &str) -> Option<[f64; N]> {
    let v: Vec<f64> = s
        .split_whitespace()
        .map(|x| x.parse().ok())
        .collect::<Option<_>>()?;
    v.try_into().ok()
}

/// Parses a results file's text; `path` only names it in errors.
pub fn parse_results(text: &str, path: &Path) -> Result<Vec<BopResult>> {
    let mut lines = text
        .lines()
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty());
    match lines.next() {
        Some((_, h)) if h.trim() == HEADER => {}
        _ => {
            return Err(DataError::new(
                path,
                format!("the first line must be '{HEADER}'"),
            ))
        }
    }
    let mut out = Vec::new();
    for (n, line) in lines {
        let bad = |what: &str| DataError::new(path, format!("line {}: {what}", n + 1));
        let f: Vec<&str> = line.split(',').map(str::trim).collect();
        if f.len() != 7 {
            return Err(bad("expected 7 comma-separated fields"));
        }
        let id = |s: &str, name: &str| {
            s.parse::<u32>()
                .map_err(|_| bad(&format!("{name} '{s}' is not an id")))
        };
        let r: [f64; 9] = floats(f[4]).ok_or_else(|| bad("R must be 9 numbers"))?;
        let t: [f64; 3] = floats(f[5]).ok_or_else(|| bad("t must be 3 numbers"))?;
        let score: f64 = f[3].parse().map_err(|_| bad("score is not a number"))?;
        let time: f64 = f[6].parse().map_err(|_| bad("time is not a number"))?;
        let pose = Pose::from_bop(&r, &t);
        if !pose.is_finite() {
            return Err(bad("the pose is not finite"));
        }
        if t.iter().any(|v| v.abs() > MAX_TRANSLATION_MM) {
            return Err(bad("t is absurdly far (over 1e12 mm)"));
        }
        // BOP writes -1 for an unknown time; NaN or infinity is no time at all.
        if !(score.is_finite() && time.is_finite()) {
            return Err(bad("score and time must be finite numbers"));
        }
        if !Pose::is_rotation(&r, ROTATION_TOLERANCE) {
            return Err(bad(
                "R is not a rotation matrix (orthonormal with determinant +1, to 1e-2)",
            ));
        }
        out.push(BopResult {
            scene_id: id(f[0], "scene_id")?,
            im_id: id(f[1], "im_id")?,
            obj_id: id(f[2], "obj_id")?,
            score,
            pose,
            time,
        });
    }
    Ok(out)
}

pub fn read_results(path: &Path) -> Result<Vec<BopResult>> {
    let text = crate::error::read_text(path)?;
    parse_results(&text, path)
}

/// The file's text; full f64 precision so that a round trip is exact.
pub fn format_results(results: &[BopResult]) -> String {
    let mut s = String::from(HEADER);
    s.push('\n');
    for r in results {
        let (rm, t) = r.pose.to_bop();
        let join = |v: &[f64]| {
            v.iter()
                .map(|x| format!("{x}"))
                .collect::<Vec<_>>()
                .join(" ")
        };
        s += &format!(
            "{},{},{},{},{},{},{}\n",
            r.scene_id,
            r.im_id,
            r.obj_id,
            r.score,
            join(&rm),
            join(&t),
            r.time
        );
    }
    s
}

/// Writes atomically.
pub fn write_results(path: &Path, results: &[BopResult]) -> Result<()> {
    let tmp = path.with_extension("csv.tmp");
    std::fs::write(&tmp, format_results(results))
        .and_then(|_| std::fs::rename(&tmp, path))
        .map_err(|e| DataError::new(path, format!("cannot write: {e}")))
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Vector3;

    #[test]
    fn results_round_trip_exactly() {
        let pose = Pose::from_axis_angle(
            &Vector3::new(0.1, 0.2, 0.3),
            Vector3::new(1.0 / 3.0, -2.5, 1000.125),
        );
        let rs = vec![BopResult {
            scene_id: 2,
            im_id: 17,
            obj_id: 5,
            score: 0.75,
            pose,
            time: 0.031,
        }];
        let back = parse_results(&format_results(&rs), Path::new("x.csv")).unwrap();
        assert_eq!(back, rs);
    }

    #[test]
    fn malformed_files_name_the_line() {
        let p = Path::new("r.csv");
        assert!(parse_results("nope\n", p).is_err());
        let row = "2,3,1,1.0,1 0 0 0 1 0 0 0 1,0 0 500,0.1";
        assert!(parse_results(&format!("{HEADER}\n{row}\n"), p).is_ok());
        // A rotation rounded to 6 digits, as BOP files store it, is one.
        let rounded = "2,3,1,1.0,0.707107 -0.707107 0 0.707107 0.707107 0 0 0 1,0 0 500,0.1";
        assert!(parse_results(&format!("{HEADER}\n{rounded}\n"), p).is_ok());
        // BOP's "time unknown".
        let unknown = "2,3,1,1.0,1 0 0 0 1 0 0 0 1,0 0 500,-1";
        assert!(parse_results(&format!("{HEADER}\n{unknown}\n"), p).is_ok());
        for bad in [
            "2,3,1,1.0,1 0 0 0 1 0 0 0,0 0 500,0.1",
            "2,3,1,1.0,1 0 0 0 1 0 0 0 1,0 0,0.1",
            "x,3,1,1.0,1 0 0 0 1 0 0 0 1,0 0 500,0.1",
            "2,3,1,1.0,1 0 0 0 1 0 0 0 1,0 0 NaN,0.1",
            "2,3,1,1.0",
            // 0.9 R, 3 R and a reflection are no rotations: scoring them would make up numbers.
            "2,3,1,1.0,0.9 0 0 0 0.9 0 0 0 0.9,0 0 500,0.1",
            "2,3,1,1.0,3 0 0 0 3 0 0 0 3,0 0 500,0.1",
            "2,3,1,1.0,-1 0 0 0 1 0 0 0 1,0 0 500,0.1",
            // A light-year away the errors overflow and score as no estimate at all.
            "2,3,1,1.0,1 0 0 0 1 0 0 0 1,0 0 1.7e308,0.1",
            "2,3,1,NaN,1 0 0 0 1 0 0 0 1,0 0 500,0.1",
            "2,3,1,1.0,1 0 0 0 1 0 0 0 1,0 0 500,inf",
        ] {
            let e = parse_results(&format!("{HEADER}\n{row}\n{bad}\n"), p).unwrap_err();
            assert!(e.to_string().contains("line 3"), "{e}");
        }
    }
}
