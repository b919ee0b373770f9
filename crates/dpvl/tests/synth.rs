//! `dpvl synth` and `dpvl render-gt` end to end: the written dataset reads back through the
//! BOP reader, its masks are the re-rendered silhouettes of its stored poses, the same seed
//! gives the same bytes, and bad input is an error.

use dpvl_data::{BopDataset, Mesh};
use dpvl_render::silhouette;
use std::path::{Path, PathBuf};

mod common;
use common::{dpvl, fails_cleanly, tmp, APE};

fn synth(out: &Path, extra: &[&str]) {
    let mut args = vec![
        "synth",
        "--model",
        APE,
        "--out",
        out.to_str().unwrap(),
        "--count",
        "12",
    ];
    args.extend_from_slice(extra);
    let o = dpvl(&args);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
}

#[test]
fn synthetic_datasets_round_trip_through_the_bop_reader() {
    let dir = tmp("rt");
    // A distractor with its own id: the ape's mesh under another name.
    let other = dir.join("obj_000042.ply");
    std::fs::copy(APE, &other).unwrap();
    let out = dir.join("ds");
    synth(
        &out,
        &["--distractors", other.to_str().unwrap(), "--seed", "3"],
    );
    let ds = BopDataset::open(&out).unwrap();
    assert_eq!(ds.scenes.len(), 1);
    let scene = &ds.scenes[0];
    assert_eq!(scene.images.len(), 12);
    let mesh = Mesh::read_ply(&ds.model_path(1, false).unwrap()).unwrap();
    assert_eq!(mesh, Mesh::read_ply(Path::new(APE)).unwrap());
    let (mut checked, mut occluded) = (0, 0);
    for im in scene.images.values() {
        let cam = ds.camera(im).unwrap();
        assert_eq!(im.instances[0].obj_id, 1);
        for (k, g) in im.instances.iter().enumerate() {
            let m = Mesh::read_ply(&ds.model_path(g.obj_id, false).unwrap()).unwrap();
            let (stored, w, h) = scene.read_mask("mask", im.im_id, k).unwrap();
            assert_eq!((w, h), (cam.width, cam.height));
            let again = silhouette(&cam, &m, &g.pose);
            assert_eq!(stored, again.mask, "image {} instance {k}", im.im_id);
            let (visib, _, _) = scene.read_mask("mask_visib", im.im_id, k).unwrap();
            assert!(
                visib.iter().zip(&stored).all(|(v, s)| !v || *s),
                "visible outside the full mask"
            );
            let info = &im.info.as_ref().unwrap()[k];
            assert_eq!(
                info.px_count_visib as usize,
                visib.iter().filter(|&&v| v).count()
            );
            occluded += (info.visib_fract < 0.99) as usize;
            checked += 1;
        }
        let rgb = dpvl_data::bop::read_rgb(&scene.rgb_path(im.im_id).unwrap()).unwrap();
        assert_eq!(rgb.dimensions(), (640, 480));
    }
    assert!(checked >= 12);
    eprintln!("{checked} instances, {occluded} partly occluded");
    std::fs::remove_dir_all(&dir).unwrap();
}

/// The target's visible fractions in a dataset `synth` wrote.
fn target_visibility(out: &Path) -> Vec<f64> {
    let ds = BopDataset::open(out).unwrap();
    ds.scenes[0]
        .images
        .values()
        .map(|im| im.info.as_ref().unwrap()[0].visib_fract)
        .collect()
}

#[test]
fn asking_for_more_occlusion_covers_more_of_the_target() {
    let dir = tmp("occ");
    let others: Vec<String> = (42..44)
        .map(|id| {
            let p = dir.join(format!("obj_0000{id}.ply"));
            std::fs::copy(APE, &p).unwrap();
            p.to_str().unwrap().to_string()
        })
        .collect();
    let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len() as f64;
    let mut means = vec![];
    for share in ["0", "1"] {
        let out = dir.join(format!("occ{share}"));
        let mut args = vec!["--seed", "5", "--occlusion", share, "--distractors"];
        args.extend(others.iter().map(String::as_str));
        synth(&out, &args);
        means.push(mean(&target_visibility(&out)));
    }
    eprintln!(
        "mean visible fraction: occlusion 0 {:.3}, 1 {:.3}",
        means[0], means[1]
    );
    // Every distractor in front (1) against none placed there on purpose (0): a planted bug that
    // ignores the flag gives the same mean both times.
    assert!(
        means[1] < means[0] - 0.05,
        "occlusion 1 left {:.3} visible, occlusion 0 {:.3}",
        means[1],
        means[0]
    );
    // A share outside 0..1 is a usage error (clap's exit code 2), before anything is written.
    let bad = dir.join("bad");
    let o = dpvl(&[
        "synth",
        "--model",
        APE,
        "--out",
        bad.to_str().unwrap(),
        "--occlusion",
        "1.5",
    ]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(2), "{err}");
    assert!(err.contains("not a share"), "{err}");
    assert!(!bad.exists());
    std::fs::remove_dir_all(&dir).unwrap();
}

fn tree_bytes(root: &Path) -> Vec<(PathBuf, Vec<u8>)> {
    let mut out = vec![];
    let mut stack = vec![root.to_path_buf()];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).unwrap() {
            let p = e.unwrap().path();
            if p.is_dir() {
                stack.push(p);
            } else {
                out.push((
                    p.strip_prefix(root).unwrap().to_path_buf(),
                    std::fs::read(&p).unwrap(),
                ));
            }
        }
    }
    out.sort();
    out
}

#[test]
fn the_same_seed_gives_the_same_bytes() {
    let dir = tmp("seed");
    let (a, b, c) = (dir.join("a"), dir.join("b"), dir.join("c"));
    synth(&a, &["--seed", "7", "--mode", "render"]);
    synth(&b, &["--seed", "7", "--mode", "render"]);
    synth(&c, &["--seed", "8", "--mode", "render"]);
    let (ta, tb, tc) = (tree_bytes(&a), tree_bytes(&b), tree_bytes(&c));
    assert!(ta.len() > 40);
    assert!(ta == tb, "same seed, different bytes");
    assert!(ta != tc, "different seeds, same bytes");
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn bad_synth_input_is_an_error() {
    let dir = tmp("bad");
    let empty = dir.join("empty.ply");
    std::fs::write(&empty, "ply\nformat ascii 1.0\nelement vertex 0\nproperty float x\nproperty float y\nproperty float z\nelement face 0\nproperty list uchar int vertex_indices\nend_header\n").unwrap();
    let out = dir.join("o");
    let o = out.to_str().unwrap();
    // One image of `model` into `out`, with `extra` flags.
    let synth_one = |model: &Path, out: &str, extra: &[&str]| {
        let mut args = vec![
            "synth",
            "--model",
            model.to_str().unwrap(),
            "--out",
            out,
            "--count",
            "1",
        ];
        args.extend_from_slice(extra);
        dpvl(&args)
    };
    let ape = Path::new(APE);
    fails_cleanly(&synth_one(&empty, o, &[]), "no triangles");
    // An upright bound that is not an angle.
    for bad in ["--upright=500", "--upright=-1", "--upright=NaN"] {
        fails_cleanly(&synth_one(ape, o, &[bad]), "--upright");
    }
    let junk = dir.join("junk.ply");
    std::fs::write(&junk, "ply\nformat ascii 1.0\nelement vertex 3\n").unwrap();
    fails_cleanly(&synth_one(&junk, o, &[]), "junk.ply");
    // An output folder that cannot be created (a file is in the way).
    let blocker = dir.join("file");
    std::fs::write(&blocker, "x").unwrap();
    let inside = blocker.join("ds");
    fails_cleanly(
        &synth_one(ape, inside.to_str().unwrap(), &[]),
        "cannot create",
    );
    fails_cleanly(
        &synth_one(ape, o, &["--backgrounds", "/no/such/dir"]),
        "/no/such/dir",
    );
    fails_cleanly(
        &dpvl(&["synth", "--model", APE, "--out", o, "--count", "0"]),
        "--count",
    );
    // A count no dataset can hold is refused before --overwrite clears the old dataset.
    let kept = dir.join("kept");
    synth(&kept, &[]);
    let before = tree_bytes(&kept);
    fails_cleanly(
        &dpvl(&[
            "synth",
            "--model",
            APE,
            "--out",
            kept.to_str().unwrap(),
            "--overwrite",
            "--count",
            "2000000",
        ]),
        "1 to 1000000",
    );
    assert!(before == tree_bytes(&kept), "the old dataset is intact");
    std::fs::remove_dir_all(&dir).unwrap();
}

/// A synth that was stopped leaves its annotations as `*.json.tmp`: the dataset is then
/// named as unfinished (not "no scene found"), and `--overwrite` replaces it.
#[test]
fn a_stopped_synth_is_named_unfinished_and_made_again_with_overwrite() {
    let dir = tmp("stopped");
    let out = dir.join("ds");
    synth(&out, &[]);
    let scene = out.join("train/000000");
    std::fs::rename(scene.join("scene_gt.json"), scene.join("scene_gt.json.tmp")).unwrap();
    let e = BopDataset::open(&out).map(|_| ()).unwrap_err().to_string();
    assert!(
        e.contains("unfinished") && e.contains("scene_gt.json.tmp") && e.contains("--overwrite"),
        "{e}"
    );
    synth(&out, &["--overwrite"]);
    assert_eq!(BopDataset::open(&out).unwrap().scenes.len(), 1);
    assert!(!scene.join("scene_gt.json.tmp").exists());
    std::fs::remove_dir_all(&dir).unwrap();
}

/// `dpvl render-gt` of the dataset `data` into `out`, with `extra` flags.
fn render_gt_into(data: &Path, out: &Path, extra: &[&str]) -> std::process::Output {
    let mut args = vec![
        "render-gt",
        "--dataset",
        data.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ];
    args.extend_from_slice(extra);
    dpvl(&args)
}

/// A dataset without camera.json (T-LESS ships camera_primesense.json): its images' own size,
/// not LINEMOD's 640x480, is the size of the masks render-gt writes for them.
#[test]
fn render_gt_takes_the_image_size_from_the_images_without_a_camera_json() {
    let dir = tmp("gt-size");
    let data = dir.join("data");
    synth(&data, &[]);
    std::fs::remove_file(data.join("camera.json")).unwrap();
    for entry in std::fs::read_dir(data.join("train/000000/rgb")).unwrap() {
        let rgb = entry.unwrap().path();
        let small = dpvl::image::open(&rgb).unwrap().resize_exact(
            320,
            240,
            dpvl::image::imageops::FilterType::Triangle,
        );
        small.save(&rgb).unwrap();
    }
    assert_eq!(
        BopDataset::open(&data).unwrap().image_size,
        Some((320, 240))
    );
    let out = dir.join("gt");
    let o = render_gt_into(&data, &out, &[]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let mask = out.join("000000/mask_visib/000000_000000.png");
    assert_eq!(
        dpvl::image::image_dimensions(&mask).unwrap(),
        (320, 240),
        "{}",
        mask.display()
    );
    std::fs::remove_dir_all(&dir).unwrap();
}

/// `render-gt --overlays` into a folder of someone else's files is refused before any mask is
/// rendered, where it wrote over the files of its names (`SSSSSS_IIIIII.jpg`); a new folder,
/// and a rerun into its own, write them.
#[test]
fn render_gt_overlays_replace_only_their_own() {
    let dir = tmp("gt-overlays");
    let data = dir.join("data");
    synth(&data, &[]);
    let (out, overlays) = (dir.join("gt"), dir.join("overlays"));
    let run = || render_gt_into(&data, &out, &["--overlays", overlays.to_str().unwrap()]);
    let theirs = overlays.join("000000_000000.jpg");
    std::fs::create_dir_all(&overlays).unwrap();
    std::fs::write(&theirs, "mine").unwrap();
    fails_cleanly(&run(), "did not write; nothing was written");
    assert_eq!(std::fs::read_to_string(&theirs).unwrap(), "mine");
    assert!(!out.exists(), "masks rendered before the refusal");
    std::fs::remove_file(&theirs).unwrap();
    for _ in 0..2 {
        let o = run();
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        assert!(dpvl::image::open(&theirs).is_ok());
    }
    std::fs::remove_dir_all(&dir).unwrap();
}

/// An image with more instances than render-gt holds (each keeps two masks in memory, and the
/// renderer's instance buffer is 16-bit) is refused before anything is rendered.
#[test]
fn render_gt_refuses_an_image_with_absurdly_many_instances() {
    let dir = tmp("gt-many");
    let data = dir.join("data");
    synth(&data, &[]);
    let scene = data.join("train/000000");
    let _ = std::fs::remove_file(scene.join("scene_gt_info.json"));
    let gt: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(scene.join("scene_gt.json")).unwrap())
            .unwrap();
    let first = gt["0"][0].clone();
    let many = serde_json::json!({ "0": vec![first; 1001] });
    std::fs::write(scene.join("scene_gt.json"), many.to_string()).unwrap();
    let out = dir.join("gt");
    let o = render_gt_into(&data, &out, &[]);
    fails_cleanly(&o, "image 0 has 1001 instances");
    assert!(
        !out.join("000000").exists(),
        "nothing written, not even the marker"
    );
    std::fs::remove_dir_all(&dir).unwrap();
}

/// An object that reaches the camera loses the triangles there, so its masks are partial:
/// written, with a warning that says how many such instances there are.
#[test]
fn render_gt_warns_of_objects_reaching_the_camera() {
    let dir = tmp("gt-near");
    let data = dir.join("data");
    synth(&data, &[]);
    let scene = data.join("train/000000");
    let _ = std::fs::remove_file(scene.join("scene_gt_info.json"));
    let path = scene.join("scene_gt.json");
    let mut gt: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
    gt["0"][0]["cam_t_m2c"] = serde_json::json!([0.0, 0.0, 40.0]);
    std::fs::write(&path, gt.to_string()).unwrap();
    let o = render_gt_into(&data, &dir.join("gt"), &[]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "{err}");
    assert!(
        err.contains("1 instances reach within 10 mm of the camera"),
        "{err}"
    );
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn render_gt_writes_masks_for_lmo() {
    let Some(lmo) = dpvl_data::testdata::lmo_dir() else {
        return;
    };
    let dir = tmp("gt");
    let o = dpvl(&[
        "render-gt",
        "--dataset",
        lmo.to_str().unwrap(),
        "--out",
        dir.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let ds = BopDataset::open(&lmo).unwrap();
    let scene = dpvl_data::Scene {
        dir: dir.join("000002"),
        ..ds.scenes[0].clone()
    };
    let mut n = 0;
    for im in scene.images.values() {
        for k in 0..im.instances.len() {
            let (full, w, h) = scene.read_mask("mask", im.im_id, k).unwrap();
            let (visib, _, _) = scene.read_mask("mask_visib", im.im_id, k).unwrap();
            assert_eq!((w, h), (640, 480));
            assert!(visib.iter().zip(&full).all(|(v, f)| !v || *f));
            n += 1;
        }
    }
    assert_eq!(n, 391);
    // LM-O has scene_gt_info.json, so render-gt leaves it alone.
    assert!(!dir.join("000002/scene_gt_info.json").exists());
    // Without one, render-gt writes it, and it reads back with the dataset.
    let bare = dir.join("bare");
    std::fs::create_dir_all(bare.join("models")).unwrap();
    std::fs::create_dir_all(bare.join("test/000002")).unwrap();
    for f in [
        "models/models_info.json",
        "models/obj_000001.ply",
        "models/obj_000005.ply",
        "models/obj_000006.ply",
        "models/obj_000008.ply",
        "models/obj_000009.ply",
        "models/obj_000010.ply",
        "models/obj_000011.ply",
        "models/obj_000012.ply",
        "test/000002/scene_gt.json",
        "test/000002/scene_camera.json",
    ] {
        std::fs::copy(lmo.join(f), bare.join(f)).unwrap();
    }
    let o = dpvl(&["render-gt", "--dataset", bare.to_str().unwrap()]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(String::from_utf8_lossy(&o.stdout).contains("scene_gt_info.json"));
    let back = BopDataset::open(&bare).unwrap();
    let ours = back.scenes[0].images[&3].info.clone().unwrap();
    let theirs = ds.scenes[0].images[&3].info.clone().unwrap();
    assert_eq!(ours.len(), theirs.len());
    for (a, b) in ours.iter().zip(&theirs) {
        assert!(
            a.bbox_obj
                .iter()
                .zip(&b.bbox_obj)
                .all(|(x, y)| (x - y).abs() <= 1),
            "{:?} vs {:?}",
            a.bbox_obj,
            b.bbox_obj
        );
    }
    // Its own masks (its marker in the scene) it may write again unasked, as after a kill.
    let o = dpvl(&["render-gt", "--dataset", bare.to_str().unwrap()]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    // Into another dataset's scene of the same name its masks would not match that scene.
    let other = dir.join("other");
    std::fs::create_dir_all(other.join("000002")).unwrap();
    std::fs::write(other.join("000002/scene_gt.json"), "{}").unwrap();
    fails_cleanly(
        &dpvl(&[
            "render-gt",
            "--dataset",
            bare.to_str().unwrap(),
            "--out",
            other.to_str().unwrap(),
            "--overwrite",
        ]),
        "is a scene of another dataset",
    );
    assert!(!other.join("000002/mask").exists());
    // Masks already there (a real dataset's own, here stand-ins without render-gt's marker)
    // are not replaced unasked.
    std::fs::remove_file(bare.join("test/000002/.dpvl-render-gt")).unwrap();
    let theirs = bare.join("test/000002/mask_visib/000003_000000.png");
    assert!(theirs.is_file());
    std::fs::write(&theirs, b"the dataset's own mask").unwrap();
    fails_cleanly(
        &dpvl(&["render-gt", "--dataset", bare.to_str().unwrap()]),
        "already has masks",
    );
    assert_eq!(std::fs::read(&theirs).unwrap(), b"the dataset's own mask");
    let o = dpvl(&[
        "render-gt",
        "--dataset",
        bare.to_str().unwrap(),
        "--overwrite",
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(std::fs::read(&theirs).unwrap().starts_with(b"\x89PNG"));
    // A model without triangles would give every instance an empty mask: refused, and the
    // masks written before stay as they are.
    let before = std::fs::read(&theirs).unwrap();
    std::fs::write(
        bare.join("models/obj_000001.ply"),
        "ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\nelement face 0\nproperty list uchar int vertex_indices\nend_header\n0 0 0\n10 0 0\n0 10 0\n",
    )
    .unwrap();
    fails_cleanly(
        &dpvl(&[
            "render-gt",
            "--dataset",
            bare.to_str().unwrap(),
            "--overwrite",
        ]),
        "the mesh has no triangles",
    );
    assert_eq!(std::fs::read(&theirs).unwrap(), before);
    std::fs::remove_dir_all(&dir).unwrap();
}

/// Synthesis never destroys what it did not write: a non-empty --out is refused; --overwrite
/// replaces an earlier synth's dataset whole (no old annotation outlives its images), and
/// refuses a folder that holds anything else, removing nothing.
#[test]
fn synth_into_an_existing_folder_destroys_nothing_it_did_not_write() {
    let dir = tmp("synth-existing");
    let out = dir.join("ds");
    let synth = |model: &str, extra: &[&str]| {
        let mut a = vec![
            "synth",
            "--model",
            model,
            "--out",
            out.to_str().unwrap(),
            "--count",
            "2",
            "--mode",
            "render",
        ];
        a.extend_from_slice(extra);
        dpvl(&a)
    };
    let args = |extra: &[&str]| synth(APE, extra);
    common::ok(&args(&["--seed", "1"]));
    fails_cleanly(&args(&["--seed", "2"]), "is not empty; pass --overwrite");
    common::ok(&args(&["--seed", "3", "--overwrite"]));
    // The overwritten dataset equals a fresh one with that seed.
    let fresh = dir.join("fresh");
    common::ok(&dpvl(&[
        "synth",
        "--model",
        APE,
        "--out",
        fresh.to_str().unwrap(),
        "--count",
        "2",
        "--mode",
        "render",
        "--seed",
        "3",
    ]));
    assert!(
        tree_bytes(&out) == tree_bytes(&fresh),
        "old files survived --overwrite"
    );
    // A folder with someone else's file: refused even with --overwrite, and kept whole.
    std::fs::write(out.join("notes.txt"), "mine").unwrap();
    fails_cleanly(&args(&["--overwrite"]), "notes.txt");
    assert!(out.join("camera.json").is_file() && out.join("notes.txt").is_file());
    // Nor inside its folders, which --overwrite removes whole: a real scene put beside the
    // synthetic one, a run beside its meshes, a file beside its images.
    std::fs::remove_file(out.join("notes.txt")).unwrap();
    for (theirs, named) in [
        ("train/000001/scene_gt.json", "000001"),
        ("models/run1/log.csv", "run1"),
        ("train/000000/rgb/notes.txt", "notes.txt"),
        ("train/000000/mask/000000_000000.jpg", "000000_000000.jpg"),
        // A folder named like a torn file is no file of ours.
        ("train.tmp/notes.txt", "train.tmp"),
    ] {
        let theirs = out.join(theirs);
        std::fs::create_dir_all(theirs.parent().unwrap()).unwrap();
        std::fs::write(&theirs, "mine").unwrap();
        let before = tree_bytes(&out);
        fails_cleanly(&args(&["--overwrite"]), named);
        assert!(
            tree_bytes(&out) == before,
            "{named}: the dataset was touched"
        );
        std::fs::remove_file(&theirs).unwrap();
        if theirs
            .parent()
            .unwrap()
            .read_dir()
            .unwrap()
            .next()
            .is_none()
        {
            std::fs::remove_dir(theirs.parent().unwrap()).unwrap();
        }
    }
    // render-gt's marker in the scene (it rendered masks into the set) is dpvl's own.
    std::fs::write(
        out.join("train/000000")
            .join(dpvl_render::dataset::RENDER_GT_MARKER),
        "",
    )
    .unwrap();
    common::ok(&args(&["--seed", "3", "--overwrite"]));
    // Backgrounds inside --out (here the earlier dataset's own images): --overwrite would
    // clear them halfway through, so it is refused and they are kept.
    let rgb = out.join("train/000000/rgb");
    let before = tree_bytes(&rgb);
    fails_cleanly(
        &args(&["--overwrite", "--backgrounds", rgb.to_str().unwrap()]),
        "is inside --out",
    );
    assert!(tree_bytes(&rgb) == before, "the backgrounds were touched");
    // A mesh inside --out (here the dataset's own model, or a distractor there) would be
    // deleted by --overwrite and written back under another name: refused, and kept.
    let own = out.join("models/obj_000001.ply");
    let before = tree_bytes(&out);
    let own = own.to_str().unwrap();
    fails_cleanly(&synth(own, &["--overwrite"]), "--model");
    fails_cleanly(
        &synth(APE, &["--overwrite", "--distractors", own]),
        "--distractors",
    );
    assert!(tree_bytes(&out) == before, "the dataset was touched");
    // A dataset that looks like ours at its top but has no marker (hand-made, or by an older
    // dpvl) is not ours to clear.
    std::fs::remove_file(out.join(dpvl::synth::SYNTH_MARKER)).unwrap();
    let before = tree_bytes(&out);
    fails_cleanly(&args(&["--overwrite"]), "nothing was removed");
    assert!(
        tree_bytes(&out) == before,
        "an unmarked dataset was touched"
    );
    std::fs::remove_dir_all(&dir).unwrap();
}

/// A model in metres (the ape scaled by 0.001) is warned about, and since the object then
/// shows in no image the synthesis fails instead of writing a useless dataset quietly.
#[test]
fn a_model_in_metres_is_warned_about_and_refused_when_invisible() {
    let dir = tmp("synth-metres");
    let mut mesh = Mesh::read_ply(Path::new(APE)).unwrap();
    for v in &mut mesh.vertices {
        *v = v.map(|c| c * 0.001);
    }
    let model = dir.join("obj_000001.ply");
    mesh.write_ply(&model).unwrap();
    let o = dpvl(&[
        "synth",
        "--model",
        model.to_str().unwrap(),
        "--out",
        dir.join("ds").to_str().unwrap(),
        "--count",
        "3",
        "--mode",
        "render",
    ]);
    fails_cleanly(&o, "not visible in any of the 3 images");
    assert!(String::from_utf8_lossy(&o.stderr).contains("is the model in metres?"));
    std::fs::remove_dir_all(&dir).unwrap();
}
