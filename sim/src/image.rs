//! RGB images for people: PNG files, rectangles and a tiny built-in bitmap font (no font files).

use std::io::BufWriter;
use std::path::Path;

/// An RGB image, row-major.
#[derive(Clone, Debug, PartialEq)]
pub struct Image {
    /// Width in pixels.
    pub width: usize,
    /// Height in pixels.
    pub height: usize,
    /// RGB bytes.
    pub data: Vec<u8>,
}

/// Errors writing a PNG.
#[derive(Debug, thiserror::Error)]
pub enum ImageError {
    /// The file could not be created or written.
    #[error("cannot write {path}: {source}: check that the folder exists and is writable")]
    Io { path: String, source: std::io::Error },
    /// The encoder failed.
    #[error("cannot encode {path} as PNG: {source}")]
    Png { path: String, source: png::EncodingError },
}

/// 3x5 glyphs, rows top to bottom, 3 bits each (MSB left).
const FONT: &[(char, [u8; 5])] = &[
    ('A', [2, 5, 7, 5, 5]),
    ('B', [6, 5, 6, 5, 6]),
    ('C', [3, 4, 4, 4, 3]),
    ('D', [6, 5, 5, 5, 6]),
    ('E', [7, 4, 6, 4, 7]),
    ('F', [7, 4, 6, 4, 4]),
    ('G', [3, 4, 5, 5, 3]),
    ('H', [5, 5, 7, 5, 5]),
    ('I', [7, 2, 2, 2, 7]),
    ('J', [1, 1, 1, 5, 2]),
    ('K', [5, 5, 6, 5, 5]),
    ('L', [4, 4, 4, 4, 7]),
    ('M', [5, 7, 7, 5, 5]),
    ('N', [6, 5, 5, 5, 5]),
    ('O', [2, 5, 5, 5, 2]),
    ('P', [6, 5, 6, 4, 4]),
    ('Q', [2, 5, 5, 6, 3]),
    ('R', [6, 5, 6, 5, 5]),
    ('S', [3, 4, 2, 1, 6]),
    ('T', [7, 2, 2, 2, 2]),
    ('U', [5, 5, 5, 5, 7]),
    ('V', [5, 5, 5, 5, 2]),
    ('W', [5, 5, 7, 7, 5]),
    ('X', [5, 5, 2, 5, 5]),
    ('Y', [5, 5, 2, 2, 2]),
    ('Z', [7, 1, 2, 4, 7]),
    ('0', [7, 5, 5, 5, 7]),
    ('1', [2, 6, 2, 2, 7]),
    ('2', [6, 1, 2, 4, 7]),
    ('3', [6, 1, 2, 1, 6]),
    ('4', [5, 5, 7, 1, 1]),
    ('5', [7, 4, 6, 1, 6]),
    ('6', [3, 4, 7, 5, 7]),
    ('7', [7, 1, 2, 2, 2]),
    ('8', [7, 5, 7, 5, 7]),
    ('9', [7, 5, 7, 1, 6]),
    ('.', [0, 0, 0, 0, 2]),
    ('-', [0, 0, 7, 0, 0]),
    (':', [0, 2, 0, 2, 0]),
    (',', [0, 0, 0, 2, 4]),
    ('/', [1, 1, 2, 4, 4]),
    ('(', [2, 4, 4, 4, 2]),
    (')', [2, 1, 1, 1, 2]),
    ('=', [0, 7, 0, 7, 0]),
    ('+', [0, 2, 7, 2, 0]),
    ('_', [0, 0, 0, 0, 7]),
];

impl Image {
    /// A blank image of one colour.
    pub fn new(width: usize, height: usize, color: [u8; 3]) -> Image {
        let mut data = Vec::with_capacity(width * height * 3);
        for _ in 0..width * height {
            data.extend_from_slice(&color);
        }
        Image { width, height, data }
    }

    /// Wraps RGB bytes (`width * height * 3` of them).
    pub fn from_rgb(width: usize, height: usize, data: Vec<u8>) -> Image {
        debug_assert_eq!(data.len(), width * height * 3);
        Image { width, height, data }
    }

    /// Sets one pixel (ignored off the image).
    pub fn put(&mut self, x: i64, y: i64, c: [u8; 3]) {
        if x >= 0 && y >= 0 && (x as usize) < self.width && (y as usize) < self.height {
            let k = (y as usize * self.width + x as usize) * 3;
            self.data[k..k + 3].copy_from_slice(&c);
        }
    }

    /// Mixes `c` into one pixel with weight `alpha` in [0, 1] (ignored off the image): translucent
    /// shading, where overlapping areas stay visible through each other.
    pub fn blend(&mut self, x: i64, y: i64, c: [u8; 3], alpha: f32) {
        if x >= 0 && y >= 0 && (x as usize) < self.width && (y as usize) < self.height {
            let k = (y as usize * self.width + x as usize) * 3;
            for (old, new) in self.data[k..k + 3].iter_mut().zip(c) {
                *old = (f32::from(*old) * (1.0 - alpha) + f32::from(new) * alpha).round() as u8;
            }
        }
    }

    /// Fills a rectangle `[x0, x1) x [y0, y1)` (clipped).
    pub fn fill(&mut self, x0: i64, y0: i64, x1: i64, y1: i64, c: [u8; 3]) {
        for y in y0.max(0)..y1.min(self.height as i64) {
            for x in x0.max(0)..x1.min(self.width as i64) {
                self.put(x, y, c);
            }
        }
    }

    /// Draws a rectangle outline `thick` pixels wide inside `[x0, x1) x [y0, y1)`.
    pub fn outline(&mut self, x0: i64, y0: i64, x1: i64, y1: i64, thick: i64, c: [u8; 3]) {
        self.fill(x0, y0, x1, y0 + thick, c);
        self.fill(x0, y1 - thick, x1, y1, c);
        self.fill(x0, y0, x0 + thick, y1, c);
        self.fill(x1 - thick, y0, x1, y1, c);
    }

    /// Draws a line (Bresenham), `thick` pixels square brush.
    pub fn line(&mut self, x0: i64, y0: i64, x1: i64, y1: i64, thick: i64, c: [u8; 3]) {
        let (dx, dy) = ((x1 - x0).abs(), -(y1 - y0).abs());
        let (sx, sy) = (if x0 < x1 { 1 } else { -1 }, if y0 < y1 { 1 } else { -1 });
        let (mut x, mut y, mut err) = (x0, y0, dx + dy);
        loop {
            self.fill(x - thick / 2, y - thick / 2, x - thick / 2 + thick, y - thick / 2 + thick, c);
            if x == x1 && y == y1 {
                break;
            }
            let e2 = 2 * err;
            if e2 >= dy {
                err += dy;
                x += sx;
            }
            if e2 <= dx {
                err += dx;
                y += sy;
            }
        }
    }

    /// Width in pixels of `text` at `scale`.
    pub fn text_width(text: &str, scale: i64) -> i64 {
        text.chars().count() as i64 * 4 * scale
    }

    /// Writes `text` (upper-cased; unknown characters are blanks) with its top-left at (x, y).
    pub fn text(&mut self, x: i64, y: i64, text: &str, scale: i64, c: [u8; 3]) {
        for (k, ch) in text.chars().enumerate() {
            let ch = ch.to_ascii_uppercase();
            let Some((_, rows)) = FONT.iter().find(|(g, _)| *g == ch) else { continue };
            let gx = x + k as i64 * 4 * scale;
            for (r, bits) in rows.iter().enumerate() {
                for b in 0..3 {
                    if bits & (4 >> b) != 0 {
                        let px = gx + b as i64 * scale;
                        let py = y + r as i64 * scale;
                        self.fill(px, py, px + scale, py + scale, c);
                    }
                }
            }
        }
    }

    /// Writes `text` on a filled background box.
    pub fn label(&mut self, x: i64, y: i64, text: &str, scale: i64, fg: [u8; 3], bg: [u8; 3]) {
        let w = Image::text_width(text, scale);
        self.fill(x, y, x + w + scale, y + 6 * scale, bg);
        self.text(x + scale, y + scale / 2 + scale / 2, text, scale, fg);
    }

    /// Saves as an 8-bit RGB PNG.
    pub fn save_png(&self, path: &Path) -> Result<(), ImageError> {
        let p = path.display().to_string();
        let file =
            std::fs::File::create(path).map_err(|source| ImageError::Io { path: p.clone(), source })?;
        let mut enc = png::Encoder::new(BufWriter::new(file), self.width as u32, self.height as u32);
        enc.set_color(png::ColorType::Rgb);
        enc.set_depth(png::BitDepth::Eight);
        let mut w = enc.write_header().map_err(|source| ImageError::Png { path: p.clone(), source })?;
        w.write_image_data(&self.data).map_err(|source| ImageError::Png { path: p.clone(), source })?;
        w.finish().map_err(|source| ImageError::Png { path: p, source })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn drawing_and_png_round_trip() {
        let mut im = Image::new(40, 20, [0, 0, 0]);
        im.outline(0, 0, 40, 20, 1, [255, 0, 0]);
        im.text(2, 2, "Ab1", 2, [255, 255, 255]);
        assert_eq!(&im.data[0..3], &[255, 0, 0]);
        // 'A' top row is .X. : pixel (2 + 2, 2) is lit, (2, 2) is not.
        let at = |x: usize, y: usize| im.data[(y * 40 + x) * 3];
        assert_eq!(at(4, 2), 255);
        assert_eq!(at(2, 2), 0);
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("t.png");
        im.save_png(&path).unwrap();
        let dec = png::Decoder::new(std::io::BufReader::new(std::fs::File::open(&path).unwrap()));
        let mut r = dec.read_info().unwrap();
        let mut buf = vec![0; r.output_buffer_size().unwrap()];
        let info = r.next_frame(&mut buf).unwrap();
        assert_eq!((info.width, info.height), (40, 20));
        assert_eq!(&buf[..info.buffer_size()], &im.data[..]);
        let err = im.save_png(Path::new("/no/such/dir/x.png")).unwrap_err().to_string();
        assert!(err.contains("/no/such/dir/x.png"));
    }

    #[test]
    fn blending_mixes_by_weight_and_clips() {
        let mut im = Image::new(2, 1, [200, 0, 100]);
        im.blend(0, 0, [0, 100, 100], 0.25);
        assert_eq!(&im.data[0..3], &[150, 25, 100]);
        assert_eq!(&im.data[3..6], &[200, 0, 100]);
        im.blend(5, 0, [0, 0, 0], 1.0);
        im.blend(-1, 0, [0, 0, 0], 1.0);
        assert_eq!(&im.data[3..6], &[200, 0, 100]);
    }
}
