//! PLY meshes: ASCII and binary (either byte order), with vertex positions, normals and
//! colours, and faces of any list index type (triangulated as fans). Parsing is `ply-rs-bw`;
//! this module maps its elements to a [`Mesh`] and checks what the parser cannot: that the
//! needed properties exist, values are finite, and faces index existing vertices.

use crate::error::{DataError, Result};
use nalgebra::Vector3;
use ply_rs_bw::parser::Parser;
use ply_rs_bw::ply::{Property, PropertyAccess};
use std::io::Write;
use std::path::Path;

/// A triangle mesh in model coordinates (mm for BOP models).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Mesh {
    pub vertices: Vec<[f32; 3]>,
    pub normals: Option<Vec<[f32; 3]>>,
    pub colors: Option<Vec<[u8; 3]>>,
    pub faces: Vec<[u32; 3]>,
}

impl Mesh {
    pub fn vertices_f64(&self) -> Vec<Vector3<f64>> {
        self.vertices
            .iter()
            .map(|v| Vector3::new(v[0] as f64, v[1] as f64, v[2] as f64))
            .collect()
    }

    /// The largest distance between two vertices (BOP's "diameter").
    ///
    /// Brute force over all pairs is quadratic (seconds for LM-O's 20k-vertex models), so the
    /// pairs are restricted to those with one end among the vertices extreme along 512
    /// directions; the two ends of a diameter are extreme along their own direction, and a
    /// direction that close finds them (the tests check the result against brute force).
    pub fn diameter(&self) -> f64 {
        let v = self.vertices_f64();
        if v.len() < 2 {
            return 0.0;
        }
        let golden = std::f64::consts::PI * (3.0 - 5f64.sqrt());
        let mut candidates: Vec<usize> = (0..256)
            .flat_map(|i| {
                let z = 1.0 - 2.0 * (i as f64 + 0.5) / 256.0;
                let r = (1.0 - z * z).sqrt();
                let d = Vector3::new(
                    r * (golden * i as f64).cos(),
                    r * (golden * i as f64).sin(),
                    z,
                );
                let dots = v.iter().map(|p| p.dot(&d));
                let (mut lo, mut hi) = ((f64::MAX, 0), (f64::MIN, 0));
                for (k, x) in dots.enumerate() {
                    if x < lo.0 {
                        lo = (x, k);
                    }
                    if x > hi.0 {
                        hi = (x, k);
                    }
                }
                [lo.1, hi.1]
            })
            .collect();
        candidates.sort_unstable();
        candidates.dedup();
        candidates
            .iter()
            .map(|&c| {
                v.iter()
                    .map(|p| (p - v[c]).norm_squared())
                    .fold(0.0, f64::max)
            })
            .fold(0.0, f64::max)
            .sqrt()
    }

    /// The exact diameter by brute force over all pairs (for checking [`Mesh::diameter`]).
    pub fn diameter_brute_force(&self) -> f64 {
        let v = self.vertices_f64();
        let mut best = 0.0f64;
        for (i, a) in v.iter().enumerate() {
            for b in &v[i + 1..] {
                best = best.max((a - b).norm_squared());
            }
        }
        best.sqrt()
    }

    /// Reads a PLY file.
    pub fn read_ply(path: &Path) -> Result<Mesh> {
        let bytes = crate::error::read_file(path)?;
        read_ply_from(&mut std::io::Cursor::new(bytes)).map_err(|m| DataError::new(path, m))
    }

    /// Parses PLY bytes held in memory (an embedded model); `name` only labels errors.
    pub fn parse_ply(bytes: &[u8], name: &str) -> Result<Mesh> {
        read_ply_from(&mut std::io::Cursor::new(bytes.to_vec()))
            .map_err(|m| DataError::new(name, m))
    }

    /// Writes a binary little-endian PLY with whatever normals and colours the mesh has.
    pub fn write_ply(&self, path: &Path) -> Result<()> {
        let err = |e: std::io::Error| DataError::new(path, format!("cannot write: {e}"));
        let mut out = Vec::new();
        let mut header =
            String::from("ply\nformat binary_little_endian 1.0\ncomment written by dpvl\n");
        header += &format!(
            "element vertex {}\nproperty float x\nproperty float y\nproperty float z\n",
            self.vertices.len()
        );
        if self.normals.is_some() {
            header += "property float nx\nproperty float ny\nproperty float nz\n";
        }
        if self.colors.is_some() {
            header += "property uchar red\nproperty uchar green\nproperty uchar blue\n";
        }
        header += &format!(
            "element face {}\nproperty list uchar int vertex_indices\nend_header\n",
            self.faces.len()
        );
        out.extend_from_slice(header.as_bytes());
        for (i, v) in self.vertices.iter().enumerate() {
            v.iter()
                .for_each(|c| out.extend_from_slice(&c.to_le_bytes()));
            if let Some(n) = &self.normals {
                n[i].iter()
                    .for_each(|c| out.extend_from_slice(&c.to_le_bytes()));
            }
            if let Some(c) = &self.colors {
                out.extend_from_slice(&c[i]);
            }
        }
        for f in &self.faces {
            out.push(3);
            f.iter()
                .for_each(|i| out.extend_from_slice(&(*i as i32).to_le_bytes()));
        }
        let tmp = path.with_extension("ply.tmp");
        let mut file = std::fs::File::create(&tmp).map_err(err)?;
        file.write_all(&out).map_err(err)?;
        drop(file);
        std::fs::rename(&tmp, path).map_err(err)
    }
}

/// One PLY element as we need it; the same type serves vertices and faces.
#[derive(Default)]
struct Element {
    pos: [Option<f64>; 3],
    normal: [Option<f64>; 3],
    color: [Option<f64>; 3],
    indices: Option<Vec<i64>>,
}

fn scalar(p: &Property) -> Option<f64> {
    Some(match *p {
        Property::Char(v) => v as f64,
        Property::UChar(v) => v as f64,
        Property::Short(v) => v as f64,
        Property::UShort(v) => v as f64,
        Property::Int(v) => v as f64,
        Property::UInt(v) => v as f64,
        Property::Float(v) => v as f64,
        Property::Double(v) => v,
        _ => return None,
    })
}

fn list(p: Property) -> Option<Vec<i64>> {
    Some(match p {
        Property::ListChar(v) => v.into_iter().map(i64::from).collect(),
        Property::ListUChar(v) => v.into_iter().map(i64::from).collect(),
        Property::ListShort(v) => v.into_iter().map(i64::from).collect(),
        Property::ListUShort(v) => v.into_iter().map(i64::from).collect(),
        Property::ListInt(v) => v.into_iter().map(i64::from).collect(),
        Property::ListUInt(v) => v.into_iter().map(i64::from).collect(),
        _ => return None,
    })
}

impl PropertyAccess for Element {
    fn new() -> Self {
        Element::default()
    }

    fn set_property(&mut self, name: String, p: Property) {
        let is_float_color = matches!(p, Property::Float(_) | Property::Double(_));
        match name.as_str() {
            "x" => self.pos[0] = scalar(&p),
            "y" => self.pos[1] = scalar(&p),
            "z" => self.pos[2] = scalar(&p),
            "nx" => self.normal[0] = scalar(&p),
            "ny" => self.normal[1] = scalar(&p),
            "nz" => self.normal[2] = scalar(&p),
            "red" | "green" | "blue" | "diffuse_red" | "diffuse_green" | "diffuse_blue" => {
                let i = match name.trim_start_matches("diffuse_") {
                    "red" => 0,
                    "green" => 1,
                    _ => 2,
                };
                // Float colours are in [0, 1], integer ones in [0, 255].
                self.color[i] = scalar(&p).map(|v| if is_float_color { v * 255.0 } else { v });
            }
            "vertex_indices" | "vertex_index" => self.indices = list(p),
            _ => {}
        }
    }
}

/// The element counts and the format version of the header must be numbers that fit a u64:
/// ply-rs panics on a longer run of digits (the fuzz suite found the version), so they are
/// checked before it reads the header.
fn check_element_counts(bytes: &[u8]) -> std::result::Result<(), String> {
    let end = bytes
        .windows(10)
        .position(|w| w == b"end_header")
        .unwrap_or(bytes.len());
    let header = String::from_utf8_lossy(&bytes[..end]);
    for line in header.lines() {
        let mut words = line.split_whitespace();
        let first = words.next();
        if first == Some("format") {
            let too_long = line
                .split(|c: char| !c.is_ascii_digit())
                .any(|run| !run.is_empty() && run.parse::<u64>().is_err());
            if too_long {
                return Err(format!("not a valid PLY header: version in '{line}'"));
            }
            continue;
        }
        if first != Some("element") {
            continue;
        }
        let count = words.nth(1).unwrap_or("");
        if count.parse::<u64>().is_err() {
            return Err(format!(
                "not a valid PLY header: element count '{count}' in '{line}'"
            ));
        }
    }
    Ok(())
}

/// ply-rs's errors are multi-line dumps of its parser's state: one line of at most 200
/// characters says the same to a user.
fn one_line(e: &dyn std::fmt::Display) -> String {
    let words: Vec<String> = e
        .to_string()
        .split_whitespace()
        .map(str::to_string)
        .collect();
    let line = words.join(" ");
    match line.char_indices().nth(200) {
        Some((cut, _)) => format!("{}...", &line[..cut]),
        None => line,
    }
}

fn read_ply_from(reader: &mut std::io::Cursor<Vec<u8>>) -> std::result::Result<Mesh, String> {
    check_element_counts(reader.get_ref())?;
    let parser = Parser::<Element>::new();
    let header = parser
        .read_header(reader)
        .map_err(|e| format!("not a valid PLY header: {}", one_line(&e)))?;
    // Each element takes at least a byte per property (and an ASCII line at least its
    // newline), so counts the rest of the file cannot hold are refused here: ply-rs would
    // otherwise read a property-less element billions of times from nothing, into memory.
    let left = reader.get_ref().len() as u64 - reader.position();
    let least: u64 = header
        .elements
        .values()
        .map(|d| (d.count as u64).saturating_mul(d.properties.len().max(1) as u64))
        .fold(0, u64::saturating_add);
    if least > left {
        return Err(format!(
            "not a valid PLY file: its header's elements need at least {least} bytes, and {left} follow it"
        ));
    }
    let mut mesh = Mesh::default();
    let mut saw_vertex = false;
    for (name, def) in &header.elements {
        let elems = parser
            .read_payload_for_element(reader, def, &header)
            .map_err(|e| format!("truncated or corrupt '{name}' data: {}", one_line(&e)))?;
        match name.as_str() {
            "vertex" => {
                saw_vertex = true;
                let has = |n: &str| def.properties.contains_key(n);
                if !(has("x") && has("y") && has("z")) {
                    return Err("the vertex element has no x, y, z properties".into());
                }
                let with_normals = has("nx") && has("ny") && has("nz");
                let with_colors = (has("red") && has("green") && has("blue"))
                    || (has("diffuse_red") && has("diffuse_green") && has("diffuse_blue"));
                let mut normals = Vec::new();
                let mut colors = Vec::new();
                for (i, e) in elems.iter().enumerate() {
                    let p = vec3(&e.pos).ok_or(format!("vertex {i} has no numeric position"))?;
                    if !p.iter().all(|v| v.is_finite()) {
                        return Err(format!("vertex {i} has a non-finite coordinate"));
                    }
                    mesh.vertices.push(p);
                    if with_normals {
                        normals
                            .push(vec3(&e.normal).ok_or(format!("vertex {i} has a bad normal"))?);
                    }
                    if with_colors {
                        let c = vec3(&e.color).ok_or(format!("vertex {i} has a bad colour"))?;
                        colors.push(c.map(|v| v.clamp(0.0, 255.0).round() as u8));
                    }
                }
                mesh.normals = with_normals.then_some(normals);
                mesh.colors = with_colors.then_some(colors);
            }
            "face" => {
                for (i, e) in elems.into_iter().enumerate() {
                    let idx = e
                        .indices
                        .ok_or(format!("face {i} has no integer vertex_indices list"))?;
                    if idx.len() < 3 {
                        return Err(format!(
                            "face {i} has {} vertices, at least 3 are needed",
                            idx.len()
                        ));
                    }
                    let idx: Vec<u32> = idx
                        .iter()
                        .map(|&v| {
                            u32::try_from(v)
                                .map_err(|_| format!("face {i} has a negative index {v}"))
                        })
                        .collect::<std::result::Result<_, _>>()?;
                    for k in 1..idx.len() - 1 {
                        mesh.faces.push([idx[0], idx[k], idx[k + 1]]);
                    }
                }
            }
            _ => {}
        }
    }
    if !saw_vertex {
        return Err("the file has no vertex element".into());
    }
    let n = mesh.vertices.len() as u32;
    if let Some((i, f)) = mesh
        .faces
        .iter()
        .enumerate()
        .find(|(_, f)| f.iter().any(|&v| v >= n))
    {
        return Err(format!(
            "face {i} indexes vertex {:?} but there are only {n}",
            f
        ));
    }
    Ok(mesh)
}

fn vec3(v: &[Option<f64>; 3]) -> Option<[f32; 3]> {
    Some([v[0]? as f32, v[1]? as f32, v[2]? as f32])
}

#[cfg(test)]
mod tests {
    use super::*;

    const ASCII: &str = "ply\nformat ascii 1.0\nelement vertex 4\nproperty float x\nproperty float y\nproperty float z\nproperty uchar red\nproperty uchar green\nproperty uchar blue\nelement face 1\nproperty list uchar int vertex_indices\nend_header\n0 0 0 255 0 0\n1 0 0 0 255 0\n1 1 0 0 0 255\n0 1 0 9 9 9\n4 0 1 2 3\n";

    fn parse(bytes: &[u8]) -> std::result::Result<Mesh, String> {
        read_ply_from(&mut std::io::Cursor::new(bytes.to_vec()))
    }

    #[test]
    fn ascii_quads_become_two_triangles() {
        let m = parse(ASCII.as_bytes()).unwrap();
        assert_eq!(m.vertices.len(), 4);
        assert_eq!(m.faces, vec![[0, 1, 2], [0, 2, 3]]);
        assert_eq!(m.colors.as_ref().unwrap()[2], [0, 0, 255]);
        assert!(m.normals.is_none());
    }

    fn binary(big_endian: bool, index_type: &str) -> Vec<u8> {
        let mut out = format!(
            "ply\nformat binary_{}_endian 1.0\nelement vertex 3\nproperty double x\nproperty double y\nproperty double z\nproperty float nx\nproperty float ny\nproperty float nz\nelement face 1\nproperty list uchar {index_type} vertex_indices\nend_header\n",
            if big_endian { "big" } else { "little" }
        )
        .into_bytes();
        let f64b = |v: f64| {
            if big_endian {
                v.to_be_bytes()
            } else {
                v.to_le_bytes()
            }
        };
        let f32b = |v: f32| {
            if big_endian {
                v.to_be_bytes()
            } else {
                v.to_le_bytes()
            }
        };
        for (x, y) in [(0.0, 0.0), (2.0, 0.0), (0.0, 3.0)] {
            for c in [x, y, -1.5] {
                out.extend_from_slice(&f64b(c));
            }
            for c in [0.0f32, 0.0, 1.0] {
                out.extend_from_slice(&f32b(c));
            }
        }
        out.push(3);
        for i in [2u32, 1, 0] {
            match index_type {
                "ushort" => out.extend_from_slice(&if big_endian {
                    (i as u16).to_be_bytes()
                } else {
                    (i as u16).to_le_bytes()
                }),
                _ => out.extend_from_slice(&if big_endian {
                    i.to_be_bytes()
                } else {
                    i.to_le_bytes()
                }),
            }
        }
        out
    }

    #[test]
    fn binary_both_byte_orders_and_index_types() {
        for be in [false, true] {
            for ty in ["uint", "ushort"] {
                let m = parse(&binary(be, ty)).unwrap();
                assert_eq!(m.vertices[1], [2.0, 0.0, -1.5], "{be} {ty}");
                assert_eq!(m.normals.as_ref().unwrap()[2], [0.0, 0.0, 1.0]);
                assert_eq!(m.faces, vec![[2, 1, 0]]);
            }
        }
    }

    #[test]
    fn every_truncation_is_an_error() {
        let full = binary(false, "uint");
        for cut in 0..full.len() {
            assert!(parse(&full[..cut]).is_err(), "truncated at {cut} parsed");
        }
        let ascii = ASCII.as_bytes();
        for cut in 0..ascii.len() - 12 {
            // Cutting the last line's trailing digits can still parse; everything before fails.
            assert!(
                parse(&ascii[..cut]).is_err(),
                "ascii truncated at {cut} parsed"
            );
        }
    }

    #[test]
    fn corrupt_content_is_an_error_not_a_panic() {
        let bad_index = ASCII.replace("4 0 1 2 3", "3 0 1 7");
        assert!(parse(bad_index.as_bytes())
            .unwrap_err()
            .contains("indexes vertex"));
        let negative = ASCII.replace("4 0 1 2 3", "3 0 -1 2");
        assert!(parse(negative.as_bytes()).is_err());
        let nan = ASCII.replace("1 1 0 0 0 255", "nan 1 0 0 0 255");
        assert!(parse(nan.as_bytes()).is_err());
        let word = ASCII.replace("1 1 0 0 0 255", "one 1 0 0 0 255");
        let e = parse(word.as_bytes()).unwrap_err();
        assert!(!e.contains('\n') && e.len() < 300, "one short line: {e}");
        let bad_header = ASCII.replace("end_header", "bogus\nend_header");
        let e = parse(bad_header.as_bytes()).unwrap_err();
        assert!(!e.contains('\n') && e.len() < 300, "one short line: {e}");
        let no_xyz = ASCII.replace("property float z\n", "");
        assert!(parse(no_xyz.as_bytes()).is_err());
        assert!(parse(b"not a ply at all").is_err());
        assert!(parse(b"").is_err());
        // A count past u64::MAX made ply-rs panic while parsing the header.
        let huge = ASCII.replace("element vertex 4", "element vertex 99999999999999999999");
        assert!(parse(huge.as_bytes())
            .unwrap_err()
            .contains("element count"));
        // A count the file cannot hold, for an element with no properties (read from
        // nothing, billions of times) and for the vertices.
        for ply in [
            "ply\nformat ascii 1.0\nelement vertex 4000000000\nend_header\n",
            "ply\nformat binary_little_endian 1.0\nelement vertex 4000000000\nend_header\n",
        ] {
            let e = parse(ply.as_bytes()).unwrap_err();
            assert!(e.contains("need at least 4000000000 bytes"), "{e}");
        }
        let many = ASCII.replace("element vertex 4", "element vertex 4000000000");
        assert!(parse(many.as_bytes()).unwrap_err().contains("bytes"));
        let two_gons = ASCII.replace("4 0 1 2 3", "2 0 1");
        assert!(parse(two_gons.as_bytes()).is_err());
        // Bytes flipped in a binary payload: either an error or a valid mesh, never a panic.
        let mut rng = 12345u64;
        let full = binary(true, "uint");
        for _ in 0..500 {
            let mut b = full.clone();
            rng = rng
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            let at = (rng >> 33) as usize % b.len();
            b[at] ^= (rng >> 20) as u8 | 1;
            let _ = parse(&b);
        }
    }

    #[test]
    fn write_then_read_round_trips() {
        let mut m = parse(ASCII.as_bytes()).unwrap();
        m.normals = Some(vec![[0.0, 0.0, 1.0]; 4]);
        let dir = std::env::temp_dir().join(format!("dpvl-ply-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("m.ply");
        m.write_ply(&path).unwrap();
        assert_eq!(Mesh::read_ply(&path).unwrap(), m);
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn a_missing_file_names_itself() {
        let e = Mesh::read_ply(Path::new("/no/such/model.ply")).unwrap_err();
        assert!(e.to_string().contains("/no/such/model.ply"));
    }
}
