//! Image files: PNG frames, animated GIFs and atomically written frame
//! directories. Rendering itself is pure (`crate::render`); this is the
//! only place that turns an [`Image`] into bytes on disk.

use std::path::{Path, PathBuf};

use anyhow::{anyhow, bail, Context as _, Result};
use image::codecs::gif::{GifEncoder, Repeat};
use image::codecs::png::{CompressionType, FilterType, PngEncoder};
use image::{ExtendedColorType, ImageEncoder};

use super::AtomicOutput;
use crate::render::Image;

/// PNG bytes of an image (fixed encoder settings: same image, same bytes).
pub fn encode_png(img: &Image) -> Result<Vec<u8>> {
    check(img)?;
    let mut out = Vec::new();
    let raw: Vec<u8> = img.pixels.iter().flatten().copied().collect();
    PngEncoder::new_with_quality(&mut out, CompressionType::Default, FilterType::Adaptive)
        .write_image(&raw, img.width, img.height, ExtendedColorType::Rgb8)
        .map_err(|e| anyhow!("PNG encoding failed: {e}"))?;
    Ok(out)
}

fn check(img: &Image) -> Result<()> {
    if img.pixels.len() != img.width as usize * img.height as usize
        || img.width == 0
        || img.height == 0
    {
        bail!(
            "image of {}x{} has {} pixels",
            img.width,
            img.height,
            img.pixels.len()
        );
    }
    Ok(())
}

/// Write one PNG file atomically.
pub fn write_png(path: &Path, img: &Image) -> Result<()> {
    let bytes = encode_png(img)?;
    let out = AtomicOutput::new(path)?;
    std::fs::write(out.path(), bytes)
        .with_context(|| format!("{}: cannot write PNG", path.display()))?;
    out.commit()
}

/// Read a PNG as 8-bit RGB (golden-image tests, tools that compare images).
pub fn read_png(path: &Path) -> Result<Image> {
    let dynimg = image::ImageReader::open(path)
        .with_context(|| format!("{}: cannot open image", path.display()))?
        .with_guessed_format()
        .with_context(|| format!("{}: cannot read image", path.display()))?
        .decode()
        .map_err(|e| anyhow!("{}: not a readable image: {e}", path.display()))?;
    let rgb = dynimg.to_rgb8();
    let (width, height) = rgb.dimensions();
    let pixels = rgb.pixels().map(|p| p.0).collect();
    Ok(Image {
        width,
        height,
        pixels,
    })
}

/// An animated GIF written frame by frame (looping), atomically: nothing
/// appears at the destination until [`GifWriter::finish`].
pub struct GifWriter {
    enc: GifEncoder<Tracked>,
    failed: std::sync::Arc<std::sync::atomic::AtomicBool>,
    guard: AtomicOutput,
    delay_ms: u32,
    frames: usize,
}

impl GifWriter {
    pub fn create(path: &Path, delay_ms: u32) -> Result<GifWriter> {
        let guard = AtomicOutput::new(path)?;
        let file = std::fs::File::create(guard.path())
            .with_context(|| format!("{}: cannot create GIF", path.display()))?;
        // Speed 10: a fixed NeuQuant sampling factor, deterministic.
        let failed = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
        let tracked = Tracked {
            inner: std::io::BufWriter::new(file),
            failed: failed.clone(),
        };
        let mut enc = GifEncoder::new_with_speed(tracked, 10);
        enc.set_repeat(Repeat::Infinite)
            .map_err(|e| anyhow!("{}: GIF encoding failed: {e}", path.display()))?;
        Ok(GifWriter {
            enc,
            failed,
            guard,
            delay_ms,
            frames: 0,
        })
    }

    pub fn add(&mut self, img: &Image) -> Result<()> {
        check(img)?;
        let rgba: Vec<u8> = img
            .pixels
            .iter()
            .flat_map(|p| [p[0], p[1], p[2], 255])
            .collect();
        let buf = image::RgbaImage::from_raw(img.width, img.height, rgba)
            .ok_or_else(|| anyhow!("bad frame buffer"))?;
        let delay = image::Delay::from_numer_denom_ms(self.delay_ms, 1);
        self.enc
            .encode_frame(image::Frame::from_parts(buf, 0, 0, delay))
            .map_err(|e| anyhow!("{}: GIF encoding failed: {e}", self.guard.dest().display()))?;
        self.frames += 1;
        Ok(())
    }

    pub fn finish(self) -> Result<()> {
        let GifWriter {
            enc,
            failed,
            guard,
            frames,
            ..
        } = self;
        if frames == 0 {
            bail!(
                "{}: an animation needs at least one frame",
                guard.dest().display()
            );
        }
        // Dropping the encoder writes the trailer and flushes the file;
        // `Tracked` remembers any write error on the way.
        drop(enc);
        if failed.load(std::sync::atomic::Ordering::SeqCst) {
            bail!("{}: cannot write GIF (disk full?)", guard.dest().display());
        }
        guard.commit()
    }
}

/// A writer that records whether any write or flush failed (the GIF
/// encoder finishes in `Drop`, where errors are otherwise lost).
struct Tracked {
    inner: std::io::BufWriter<std::fs::File>,
    failed: std::sync::Arc<std::sync::atomic::AtomicBool>,
}

impl std::io::Write for Tracked {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        self.inner
            .write(buf)
            .inspect_err(|_| self.failed.store(true, std::sync::atomic::Ordering::SeqCst))
    }
    fn flush(&mut self) -> std::io::Result<()> {
        self.inner
            .flush()
            .inspect_err(|_| self.failed.store(true, std::sync::atomic::Ordering::SeqCst))
    }
}

impl Drop for Tracked {
    fn drop(&mut self) {
        use std::io::Write;
        if self.inner.flush().is_err() {
            self.failed.store(true, std::sync::atomic::Ordering::SeqCst);
        }
    }
}

/// Write an animated GIF atomically (`delay_ms` per frame).
pub fn write_gif(path: &Path, frames: &[Image], delay_ms: u32) -> Result<()> {
    let mut g = GifWriter::create(path, delay_ms)?;
    for f in frames {
        g.add(f)?;
    }
    g.finish()
}

/// A directory of frames written under a temporary name and renamed into
/// place by [`FrameDir::commit`] (an old directory of that name is replaced;
/// a failure leaves nothing behind).
pub struct FrameDir {
    guard: AtomicOutput,
}

impl FrameDir {
    pub fn create(dest: &Path) -> Result<FrameDir> {
        if dest.exists() && !dest.is_dir() {
            bail!(
                "{}: output exists and is not a directory (choose another -o)",
                dest.display()
            );
        }
        let guard = AtomicOutput::new(dest)?;
        std::fs::create_dir(guard.path())
            .with_context(|| format!("{}: cannot create output directory", dest.display()))?;
        Ok(FrameDir { guard })
    }

    /// File name of frame `number` (1-based): frame_00001.png.
    pub fn frame_name(number: usize) -> String {
        format!("frame_{number:05}.png")
    }

    /// Write frame `number` (1-based).
    pub fn write_frame(&self, number: usize, img: &Image) -> Result<PathBuf> {
        let p = self.guard.path().join(Self::frame_name(number));
        std::fs::write(&p, encode_png(img)?)
            .with_context(|| format!("{}: cannot write frame", self.guard.dest().display()))?;
        Ok(p)
    }

    /// Where the directory is being written (for files made by other writers).
    pub fn temp_path(&self) -> &Path {
        self.guard.path()
    }

    /// Write another file (e.g. the animation) into the directory.
    pub fn write_file(&self, name: &str, bytes: &[u8]) -> Result<()> {
        std::fs::write(self.guard.path().join(name), bytes)
            .with_context(|| format!("{}: cannot write {name}", self.guard.dest().display()))
    }

    pub fn commit(self) -> Result<()> {
        self.guard.commit()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn png_round_trip_and_deterministic() {
        let img = Image {
            width: 3,
            height: 2,
            pixels: vec![
                [1, 2, 3],
                [255, 0, 0],
                [0, 255, 0],
                [9, 9, 9],
                [0, 0, 255],
                [7, 8, 9],
            ],
        };
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("a.png");
        write_png(&p, &img).unwrap();
        assert_eq!(read_png(&p).unwrap(), img);
        assert_eq!(encode_png(&img).unwrap(), encode_png(&img).unwrap());
        let (g1, g2) = (dir.path().join("a.gif"), dir.path().join("b.gif"));
        write_gif(&g1, &[img.clone(), img.clone()], 100).unwrap();
        write_gif(&g2, &[img.clone(), img], 100).unwrap();
        let g = std::fs::read(&g1).unwrap();
        assert_eq!(&g[..3], b"GIF");
        assert_eq!(g, std::fs::read(&g2).unwrap());
        assert!(write_gif(&dir.path().join("c.gif"), &[], 100).is_err());
        assert!(!dir.path().join("c.gif").exists());
    }

    #[test]
    fn frame_dir_is_atomic() {
        let dir = tempfile::tempdir().unwrap();
        let dest = dir.path().join("frames");
        let img = Image {
            width: 1,
            height: 1,
            pixels: vec![[0, 0, 0]],
        };
        {
            let fd = FrameDir::create(&dest).unwrap();
            fd.write_frame(1, &img).unwrap();
            // dropped without commit
        }
        assert!(!dest.exists());
        assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 0);
        let fd = FrameDir::create(&dest).unwrap();
        fd.write_frame(1, &img).unwrap();
        fd.commit().unwrap();
        assert!(dest.join("frame_00001.png").is_file());
    }
}
