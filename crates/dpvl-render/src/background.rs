//! Backgrounds for synthetic images: procedural ones by default (value noise, gradients,
//! random shapes, stripes and checkers), or random crops of a folder of photos (as PVNet uses
//! SUN397). An unreadable photo is skipped with a warning.

use image::{imageops, RgbImage};
use rand::Rng;
use std::path::{Path, PathBuf};

/// Where backgrounds come from.
#[derive(Clone, Debug, Default)]
pub enum Backgrounds {
    #[default]
    Procedural,
    /// The image files of a folder.
    Photos(Vec<PathBuf>),
}

impl Backgrounds {
    /// Lists the `.jpg`, `.jpeg` and `.png` files of `dir`. Errors when there are none.
    pub fn from_folder(dir: &Path) -> Result<Backgrounds, String> {
        let entries = std::fs::read_dir(dir)
            .map_err(|e| format!("{}: cannot list backgrounds: {e}", dir.display()))?;
        let mut files: Vec<PathBuf> = entries
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| {
                p.extension().and_then(|e| e.to_str()).is_some_and(|e| {
                    matches!(e.to_ascii_lowercase().as_str(), "jpg" | "jpeg" | "png")
                })
            })
            .collect();
        files.sort();
        if files.is_empty() {
            return Err(format!("{}: no .jpg or .png backgrounds", dir.display()));
        }
        Ok(Backgrounds::Photos(files))
    }

    /// A `width x height` background. Photos are tried up to 8 times (a broken file gives a
    /// warning on stderr and another pick); then a procedural one is used.
    pub fn sample<R: Rng>(&self, rng: &mut R, width: u32, height: u32) -> RgbImage {
        if let Backgrounds::Photos(files) = self {
            for _ in 0..8 {
                let path = &files[rng.gen_range(0..files.len())];
                match dpvl_data::bop::read_image(path) {
                    Ok(img) => return random_crop(rng, &img.into_rgb8(), width, height),
                    Err(e) => eprintln!("warning: skipping background {e}"),
                }
            }
        }
        procedural(rng, width, height)
    }
}

/// A random crop of `img` at a random scale, resized to `width x height`, maybe mirrored.
fn random_crop<R: Rng>(rng: &mut R, img: &RgbImage, width: u32, height: u32) -> RgbImage {
    let (w, h) = img.dimensions();
    if w < 2 || h < 2 {
        return procedural(rng, width, height);
    }
    let aspect = width as f64 / height as f64;
    let max_w = (w as f64).min(h as f64 * aspect);
    let cw = (max_w * rng.gen_range(0.5..=1.0)).max(2.0) as u32;
    let ch = ((cw as f64 / aspect) as u32).clamp(2, h);
    let x = rng.gen_range(0..=w - cw.min(w));
    let y = rng.gen_range(0..=h - ch);
    let crop = imageops::crop_imm(img, x, y, cw.min(w), ch).to_image();
    let mut out = imageops::resize(&crop, width, height, imageops::FilterType::Triangle);
    if rng.gen_bool(0.5) {
        imageops::flip_horizontal_in_place(&mut out);
    }
    out
}

fn random_color<R: Rng>(rng: &mut R) -> [f32; 3] {
    [
        rng.gen_range(0.0..255.0),
        rng.gen_range(0.0..255.0),
        rng.gen_range(0.0..255.0),
    ]
}

/// Value noise on a coarse random grid, bilinearly interpolated, summed over octaves.
fn value_noise<R: Rng>(rng: &mut R, width: u32, height: u32) -> Vec<f32> {
    let mut out = vec![0.0f32; (width * height) as usize];
    let mut amp = 1.0;
    let mut cell = rng.gen_range(8.0..40.0f32);
    let mut total = 0.0;
    for _ in 0..4 {
        let gw = (width as f32 / cell) as usize + 2;
        let gh = (height as f32 / cell) as usize + 2;
        let grid: Vec<f32> = (0..gw * gh).map(|_| rng.gen_range(0.0..1.0)).collect();
        for y in 0..height {
            let fy = y as f32 / cell;
            let (y0, ty) = (fy as usize, fy.fract());
            for x in 0..width {
                let fx = x as f32 / cell;
                let (x0, tx) = (fx as usize, fx.fract());
                let g = |i: usize, j: usize| grid[j * gw + i];
                let top = g(x0, y0) * (1.0 - tx) + g(x0 + 1, y0) * tx;
                let bottom = g(x0, y0 + 1) * (1.0 - tx) + g(x0 + 1, y0 + 1) * tx;
                out[(y * width + x) as usize] += amp * (top * (1.0 - ty) + bottom * ty);
            }
        }
        total += amp;
        amp *= 0.5;
        cell = (cell / 2.0).max(1.0);
    }
    out.iter_mut().for_each(|v| *v /= total);
    out
}

/// A procedural background: a noise or gradient base in two random colours, with random
/// rectangles, discs and stripes on top.
pub fn procedural<R: Rng>(rng: &mut R, width: u32, height: u32) -> RgbImage {
    if width == 0 || height == 0 {
        return RgbImage::new(width, height);
    }
    let (c0, c1) = (random_color(rng), random_color(rng));
    let t: Vec<f32> = if rng.gen_bool(0.6) {
        // Noise at a quarter of the resolution, upsampled: smooth anyway, and 16x cheaper.
        let (qw, qh) = (width.div_ceil(4).max(1), height.div_ceil(4).max(1));
        let q = value_noise(rng, qw, qh);
        let small =
            image::ImageBuffer::<image::Luma<f32>, Vec<f32>>::from_raw(qw, qh, q).expect("sized");
        imageops::resize(&small, width, height, imageops::FilterType::Triangle).into_raw()
    } else {
        let a: f32 = rng.gen_range(0.0..std::f32::consts::TAU);
        let (ca, sa) = (a.cos(), a.sin());
        let span = width as f32 * ca.abs() + height as f32 * sa.abs();
        (0..width * height)
            .map(|i| {
                let (x, y) = ((i % width) as f32, (i / width) as f32);
                ((x * ca + y * sa) / span + 0.5).clamp(0.0, 1.0)
            })
            .collect()
    };
    let raw: Vec<u8> = t
        .iter()
        .flat_map(|&v| [0, 1, 2].map(|k| (c0[k] + (c1[k] - c0[k]) * v) as u8))
        .collect();
    let mut img = RgbImage::from_raw(width, height, raw).expect("sized");
    for _ in 0..rng.gen_range(0..12) {
        let c = random_color(rng).map(|v| v as u8);
        let (cx, cy) = (
            rng.gen_range(0..width) as f32,
            rng.gen_range(0..height) as f32,
        );
        // At least an empty range's worth above 10 px, for an image narrower than 30 px.
        let size = rng.gen_range(10.0..(width as f32 / 3.0).max(11.0));
        let kind = rng.gen_range(0..3);
        let (ang, period) = (
            rng.gen_range(0.0..std::f32::consts::PI),
            rng.gen_range(4.0..24.0f32),
        );
        for y in (cy - size).max(0.0) as u32..((cy + size) as u32).min(height) {
            for x in (cx - size).max(0.0) as u32..((cx + size) as u32).min(width) {
                let (dx, dy) = (x as f32 - cx, y as f32 - cy);
                let hit = match kind {
                    0 => true,
                    1 => dx * dx + dy * dy < size * size,
                    _ => ((dx * ang.cos() + dy * ang.sin()) / period).floor() as i64 % 2 == 0,
                };
                if hit {
                    img.put_pixel(x, y, image::Rgb(c));
                }
            }
        }
    }
    img
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    /// Sizes down to none at all are drawn, not a panic (an empty random range).
    #[test]
    fn procedural_backgrounds_of_any_size_are_drawn() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        for (w, h) in [(0, 0), (0, 5), (1, 1), (7, 300), (29, 29), (30, 2)] {
            for _ in 0..20 {
                assert_eq!(procedural(&mut rng, w, h).dimensions(), (w, h));
            }
        }
    }

    #[test]
    fn procedural_backgrounds_vary_and_repeat_for_a_seed() {
        let a = procedural(&mut ChaCha8Rng::seed_from_u64(1), 64, 48);
        let b = procedural(&mut ChaCha8Rng::seed_from_u64(1), 64, 48);
        let c = procedural(&mut ChaCha8Rng::seed_from_u64(2), 64, 48);
        assert_eq!(a, b);
        assert_ne!(a, c);
        // Not flat: some spread of intensities.
        let px: Vec<u8> = a.pixels().map(|p| p[0]).collect();
        assert!(px.iter().max().unwrap() - px.iter().min().unwrap() > 5);
    }

    #[test]
    fn unreadable_photos_are_skipped() {
        let dir = std::env::temp_dir().join(format!("dpvl-bg-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        std::fs::write(dir.join("broken.jpg"), b"not a jpeg").unwrap();
        RgbImage::from_pixel(20, 10, image::Rgb([200, 10, 10]))
            .save(dir.join("red.png"))
            .unwrap();
        let bg = Backgrounds::from_folder(&dir).unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        for _ in 0..5 {
            let img = bg.sample(&mut rng, 32, 24);
            assert_eq!(img.dimensions(), (32, 24));
        }
        std::fs::remove_dir_all(&dir).unwrap();
        assert!(Backgrounds::from_folder(Path::new("/no/such/dir")).is_err());
    }

    /// A pipe named like a photo is skipped, not read: opening it would block until a writer
    /// came, so the synthesis hung. Sampled on a thread, so that a hang fails the test.
    #[test]
    fn a_pipe_among_the_photos_is_skipped() {
        let dir = std::env::temp_dir().join(format!("dpvl-bg-fifo-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let fifo = dir.join("pipe.jpg");
        dpvl_data::testdata::make_fifo(&fifo);
        let bg = Backgrounds::from_folder(&dir).unwrap();
        let (tx, rx) = std::sync::mpsc::channel();
        std::thread::spawn(move || {
            let img = bg.sample(&mut ChaCha8Rng::seed_from_u64(3), 32, 24);
            tx.send(img.dimensions()).unwrap();
        });
        let got = rx.recv_timeout(std::time::Duration::from_secs(20));
        std::fs::remove_dir_all(&dir).unwrap();
        assert_eq!(got, Ok((32, 24)), "sampling a folder holding a pipe hung");
    }
}
