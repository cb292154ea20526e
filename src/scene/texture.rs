//! Textures for reflectance and emission: decoded under size limits, sampled in linear space.
//!
//! glTF's `baseColorTexture` and `emissiveTexture` hold sRGB-encoded colour (glTF 2.0 §3.9.2), so
//! texels are kept as 8-bit sRGB and decoded to linear per sample (a 256-entry table). Sampling is
//! bilinear with the sampler's wrap modes, after `KHR_texture_transform`.

use glam::Vec2;

/// Texture coordinate wrapping (glTF sampler `wrapS` / `wrapT`).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Wrap {
    Repeat,
    Clamp,
    Mirror,
}

impl Wrap {
    /// Maps texel index `i` (possibly out of range) into `0..n`.
    fn index(self, i: i64, n: i64) -> i64 {
        match self {
            Wrap::Repeat => i.rem_euclid(n),
            Wrap::Clamp => i.clamp(0, n - 1),
            Wrap::Mirror => {
                let p = i.rem_euclid(2 * n);
                if p < n {
                    p
                } else {
                    2 * n - 1 - p
                }
            }
        }
    }
}

/// A decoded image: RGBA8, sRGB-encoded colour, row 0 at the top (v = 0).
#[derive(Clone, Debug, PartialEq)]
pub struct Texture {
    pub width: u32,
    pub height: u32,
    pub texels: Vec<[u8; 4]>,
    /// The PNG or JPEG bytes it was decoded from (shared between clones), so a baked glTF can
    /// carry the image as it came; `None` for a texture made in code.
    pub encoded: Option<std::sync::Arc<[u8]>>,
}

/// How a material uses a texture.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct TextureRef {
    /// Index into [`super::Scene::textures`].
    pub texture: usize,
    /// `TEXCOORD_n` set (after `KHR_texture_transform`'s override).
    pub texcoord: u32,
    pub wrap: [Wrap; 2],
    /// `uv' = [a b c; d e f] · (u, v, 1)` (KHR_texture_transform: translation · rotation · scale).
    pub transform: [[f32; 3]; 2],
}

impl TextureRef {
    pub fn apply(&self, uv: Vec2) -> Vec2 {
        let t = &self.transform;
        Vec2::new(t[0][0] * uv.x + t[0][1] * uv.y + t[0][2], t[1][0] * uv.x + t[1][1] * uv.y + t[1][2])
    }

    /// KHR_texture_transform's matrix from offset, rotation (radians, counter-clockwise) and scale.
    pub fn transform_from(offset: [f32; 2], rotation: f32, scale: [f32; 2]) -> [[f32; 3]; 2] {
        let (s, c) = rotation.sin_cos();
        // T · R · S with R = [c s; -s c] as the extension defines it.
        [[c * scale[0], s * scale[1], offset[0]], [-s * scale[0], c * scale[1], offset[1]]]
    }

    pub const IDENTITY: [[f32; 3]; 2] = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]];
}

/// sRGB → linear for each 8-bit code (IEC 61966-2-1).
fn srgb_table() -> &'static [f32; 256] {
    static TABLE: std::sync::OnceLock<[f32; 256]> = std::sync::OnceLock::new();
    TABLE.get_or_init(|| {
        let mut t = [0.0f32; 256];
        for (i, v) in t.iter_mut().enumerate() {
            let c = i as f64 / 255.0;
            *v = if c <= 0.04045 { c / 12.92 } else { ((c + 0.055) / 1.055).powf(2.4) } as f32;
        }
        t
    })
}

impl Texture {
    /// Width and height as the image's header declares them (nothing is decoded).
    pub fn dimensions(bytes: &[u8]) -> Result<(u32, u32), String> {
        let reader = image::ImageReader::new(std::io::Cursor::new(bytes))
            .with_guessed_format()
            .map_err(|e| format!("cannot read the image: {e}"))?;
        reader.into_dimensions().map_err(|e| format!("cannot read the image header: {e}"))
    }

    /// Decodes PNG or JPEG bytes, refusing images larger than `max_pixels` before decoding them.
    pub fn decode(bytes: &[u8], max_pixels: u64) -> Result<Texture, String> {
        let (w, h) = Texture::dimensions(bytes)?;
        let pixels = u64::from(w) * u64::from(h);
        if pixels > max_pixels {
            return Err(format!("the image is {w}×{h} ({pixels} pixels), more than the limit of {max_pixels}"));
        }
        let mut reader = image::ImageReader::new(std::io::Cursor::new(bytes))
            .with_guessed_format()
            .map_err(|e| format!("cannot read the image: {e}"))?;
        let mut limits = image::Limits::default();
        limits.max_image_width = Some(w);
        limits.max_image_height = Some(h);
        // RGBA8 of the declared size plus the decoder's working memory.
        limits.max_alloc = Some(pixels.saturating_mul(8).saturating_add(64 << 20));
        reader.limits(limits);
        let img = reader.decode().map_err(|e| format!("cannot decode the image: {e}"))?.to_rgba8();
        let (width, height) = img.dimensions();
        let texels = img.pixels().map(|p| p.0).collect();
        Ok(Texture { width, height, texels, encoded: Some(bytes.into()) })
    }

    /// Bilinear, linear-space RGB at texture coordinates `uv` (glTF: (0, 0) is the top left).
    pub fn sample(&self, uv: Vec2, wrap: [Wrap; 2]) -> [f32; 3] {
        let (w, h) = (i64::from(self.width), i64::from(self.height));
        if w == 0 || h == 0 || !uv.is_finite() {
            return [1.0; 3];
        }
        let x = f64::from(uv.x) * w as f64 - 0.5;
        let y = f64::from(uv.y) * h as f64 - 0.5;
        let (x0, y0) = (x.floor(), y.floor());
        let (fx, fy) = ((x - x0) as f32, (y - y0) as f32);
        let lut = srgb_table();
        let texel = |i: i64, j: i64| {
            let (i, j) = (wrap[0].index(i, w), wrap[1].index(j, h));
            let t = self.texels[(j * w + i) as usize];
            [lut[t[0] as usize], lut[t[1] as usize], lut[t[2] as usize]]
        };
        let (i, j) = (x0 as i64, y0 as i64);
        let (a, b, c, d) = (texel(i, j), texel(i + 1, j), texel(i, j + 1), texel(i + 1, j + 1));
        let mut out = [0.0f32; 3];
        for k in 0..3 {
            let top = a[k] + (b[k] - a[k]) * fx;
            let bottom = c[k] + (d[k] - c[k]) * fx;
            out[k] = top + (bottom - top) * fy;
        }
        out
    }

    /// Mean linear RGB over the texture-space triangle `uv` (after `r.apply`): the reflectance (or
    /// emission) an element covering it carries. Sampled on a barycentric grid fine enough to touch
    /// about every texel it covers (at most 32 × 32 points).
    pub fn triangle_mean(&self, r: &TextureRef, uv: [Vec2; 3]) -> [f32; 3] {
        let t = uv.map(|p| r.apply(p));
        let texel_area = ((t[1] - t[0]).perp_dot(t[2] - t[0]) * 0.5).abs() * self.width as f32 * self.height as f32;
        let n = (texel_area.max(1.0).sqrt().ceil() as usize).clamp(2, 32);
        let mut sum = [0.0f64; 3];
        let mut count = 0usize;
        for i in 0..n {
            for j in 0..n - i {
                // Centroids of the grid's upward sub-triangles: an equal-weight rule over the triangle.
                let (a, b) = ((i as f32 + 1.0 / 3.0) / n as f32, (j as f32 + 1.0 / 3.0) / n as f32);
                let p = t[0] + (t[1] - t[0]) * a + (t[2] - t[0]) * b;
                let s = self.sample(p, r.wrap);
                for k in 0..3 {
                    sum[k] += f64::from(s[k]);
                }
                count += 1;
            }
        }
        sum.map(|v| (v / count as f64) as f32)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn checker() -> Texture {
        // 2 × 2: white, black / black, white (sRGB codes).
        Texture { width: 2, height: 2, texels: vec![[255; 4], [0, 0, 0, 255], [0, 0, 0, 255], [255; 4]], encoded: None }
    }

    #[test]
    fn wraps_and_filters() {
        let t = checker();
        let r = |wrap| TextureRef { texture: 0, texcoord: 0, wrap, transform: TextureRef::IDENTITY };
        // Texel centres read exactly; sRGB 255 is linear 1.
        assert_eq!(t.sample(Vec2::new(0.25, 0.25), [Wrap::Repeat; 2]), [1.0; 3]);
        assert_eq!(t.sample(Vec2::new(0.75, 0.25), [Wrap::Repeat; 2]), [0.0; 3]);
        // Repeat: one period on is the same.
        assert_eq!(t.sample(Vec2::new(1.25, 2.25), [Wrap::Repeat; 2]), [1.0; 3]);
        // Clamp: far left stays on the left column.
        assert_eq!(t.sample(Vec2::new(-3.0, 0.25), [Wrap::Clamp; 2]), [1.0; 3]);
        // Mirror: just past the right edge reads the right column.
        assert_eq!(t.sample(Vec2::new(1.2, 0.25), [Wrap::Mirror, Wrap::Clamp]), [0.0; 3]);
        // The mean over the whole square is half white.
        let half = t.triangle_mean(&r([Wrap::Repeat; 2]), [Vec2::ZERO, Vec2::new(2.0, 0.0), Vec2::new(0.0, 2.0)]);
        assert!((half[0] - 0.5).abs() < 0.05, "{half:?}");
        // sRGB 128 is about 0.216 linear.
        let grey = Texture { width: 1, height: 1, texels: vec![[128, 128, 128, 255]], encoded: None };
        assert!((grey.sample(Vec2::splat(0.5), [Wrap::Clamp; 2])[0] - 0.2158).abs() < 1e-3);
    }

    #[test]
    fn transform_matches_the_extension() {
        // Scale 2 then offset 0.5: u' = 2u + 0.5.
        let m = TextureRef::transform_from([0.5, 0.0], 0.0, [2.0, 1.0]);
        let r = TextureRef { texture: 0, texcoord: 0, wrap: [Wrap::Repeat; 2], transform: m };
        assert_eq!(r.apply(Vec2::new(0.25, 0.5)), Vec2::new(1.0, 0.5));
        // A quarter turn maps (1, 0) to (0, −1) (the extension's rotation is counter-clockwise in UV
        // space, where v points down).
        let q = TextureRef::transform_from([0.0, 0.0], std::f32::consts::FRAC_PI_2, [1.0, 1.0]);
        let r = TextureRef { transform: q, ..r };
        assert!((r.apply(Vec2::X) - Vec2::new(0.0, -1.0)).length() < 1e-6);
    }

    #[test]
    fn oversized_images_are_refused_before_decoding() {
        let mut png = Vec::new();
        let img = image::RgbaImage::new(64, 64);
        img.write_to(&mut std::io::Cursor::new(&mut png), image::ImageFormat::Png).unwrap();
        assert!(Texture::decode(&png, 100).unwrap_err().contains("limit"));
        assert_eq!(Texture::decode(&png, 10_000).unwrap().width, 64);
        assert!(Texture::decode(b"not an image", 100).is_err());
    }
}
