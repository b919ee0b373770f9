//! The embedded default object: the LINEMOD ape (see `assets/README.md`), compiled in so
//! that `dpvl demo` runs on a fresh clone with nothing else.

use dpvl_data::bop::ModelInfo;
use dpvl_data::Mesh;
use dpvl_render::poses::PoseSampling;

const APE_PLY: &[u8] = include_bytes!("../../../assets/models/obj_000001.ply");
const APE_INFO: &str = include_str!("../../../assets/models/models_info.json");

/// The LM-O object id of the ape.
pub const APE_ID: u32 = 1;

/// The ape mesh (mm, with normals and colours).
pub fn ape_mesh() -> Mesh {
    Mesh::parse_ply(APE_PLY, "embedded ape model").expect("the embedded ape model is valid")
}

/// The ape's BOP `models_info.json` entry.
pub fn ape_info() -> ModelInfo {
    dpvl_data::bop::parse_models_info(APE_INFO, "embedded models_info.json")
        .expect("the embedded models_info.json is valid")
        .remove(&APE_ID)
        .expect("the embedded models_info.json has the ape")
}

/// The shipped ape model of this clone (models/README.md is its model card).
pub const SHIPPED_APE: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/../../models/ape.safetensors");
/// The shipped driller (`models/driller.safetensors`), where the repository is: `dpvl fit`'s
/// warm start.
pub const SHIPPED_DRILLER: &str = concat!(
    env!("CARGO_MANIFEST_DIR"),
    "/../../models/driller.safetensors"
);

/// The views the shipped ape was last trained on, so that `dpvl demo` shows it on the views it
/// is for: upright, seen from above as on a table (LM-O's test views; the model's +z within 45
/// degrees of image up), 0.4-1.5 m away. docs/EXPERIMENTS.md has why ("upright training poses").
pub fn shipped_ape_poses() -> PoseSampling {
    PoseSampling {
        upright_deg: Some(45.0),
        ..Default::default()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_embedded_ape_is_the_lmo_ape() {
        let m = ape_mesh();
        assert_eq!(m.vertices.len(), 5841);
        assert_eq!(m.faces.len(), 11678);
        assert!(m.normals.is_some() && m.colors.is_some());
        let info = ape_info();
        assert!((m.diameter() - info.diameter).abs() < 0.5);
        if let Some(lmo) = dpvl_data::testdata::lmo_dir() {
            let original = Mesh::read_ply(&lmo.join("models/obj_000001.ply")).unwrap();
            assert_eq!(original, m, "the bundled binary PLY is a lossless copy");
        }
    }
}
