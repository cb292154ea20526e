//! Output files: EXR (linear, scene-referred radiance), PNG (display-ready sRGB) and the JSON
//! report, behind one registry ([`Format::ALL`]) that the CLI's `-o` and the server's routes, caches
//! and stored results all derive from.
//!
//! A format is one [`Spec`]: its file name (the extension `-o` dispatches on), media type, whether
//! its bytes depend on the view's size and display transform, and its encoder. Every encoder takes
//! the same [`Frame`] state — the meshed scene, the solve's per-element values and the view — and
//! renders the picture only if it needs one, so a format made from the mesh itself is one more
//! encoder and one more entry.
//!
//! EXR keeps the renderer's numbers: RGB radiance in W·m⁻²·sr⁻¹ as 32-bit floats plus coverage in A,
//! ZIP-compressed, so it compares directly with a path tracer. PNG is for eyes: radiance × exposure,
//! then a tone curve, then the sRGB transfer function, 8 bits per channel, background black.
//!
//! Defaults: exposure [`Exposure::Auto`] — scale so the log-average luminance of covered pixels maps
//! to middle grey 0.18 (Reinhard et al. 2002's key value); tone curve [`ToneMap::Aces`] — Narkowicz's
//! 2015 fit of the ACES filmic curve, which keeps highlights (the light) from clipping harshly.

use crate::color::Radiosity;
use crate::render::LinearImage;
use crate::report::{Report, ReportInput};
use std::io::Cursor;
use std::sync::OnceLock;
use thiserror::Error;

#[derive(Debug, Error)]
pub enum OutputError {
    #[error("PNG encoding failed: {0}")]
    Png(String),
    #[error("EXR encoding failed: {0}")]
    Exr(String),
    #[error("the report could not be encoded: {0}")]
    Report(String),
    #[error("the scene could not be baked: {0}")]
    Bake(String),
    #[error("unknown output format {0:?} (use {list})", list = Format::extensions())]
    UnknownFormat(String),
}

/// Middle grey: the display value auto exposure gives the log-average luminance.
pub const AUTO_EXPOSURE_KEY: f64 = 0.18;

/// How bright to display. Written as `auto` or a number of stops (`-1.5`), in flags, query
/// strings and JSON alike.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub enum Exposure {
    /// From the image's log-average luminance (see the module docs).
    #[default]
    Auto,
    /// Fixed exposure in stops: radiance × 2^EV.
    Ev(f64),
}

impl std::str::FromStr for Exposure {
    type Err = String;
    fn from_str(s: &str) -> Result<Exposure, String> {
        if s.trim().eq_ignore_ascii_case("auto") {
            return Ok(Exposure::Auto);
        }
        s.trim()
            .parse::<f64>()
            .map(Exposure::Ev)
            .map_err(|_| format!("exposure {s:?}: expected `auto` or a number of stops"))
    }
}

impl std::fmt::Display for Exposure {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Exposure::Auto => f.write_str("auto"),
            Exposure::Ev(ev) => write!(f, "{ev}"),
        }
    }
}

impl serde::Serialize for Exposure {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        match self {
            Exposure::Auto => s.serialize_str("auto"),
            Exposure::Ev(ev) => s.serialize_f64(*ev),
        }
    }
}

/// Reads `"auto"`, a number, or a number as a string (query strings carry only strings); `null`
/// is `auto` too (the stored form of format 1 wrote automatic exposure as `null`).
impl<'de> serde::Deserialize<'de> for Exposure {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        struct V;
        impl serde::de::Visitor<'_> for V {
            type Value = Exposure;
            fn expecting(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
                f.write_str("`auto` or a number of stops")
            }
            fn visit_str<E: serde::de::Error>(self, s: &str) -> Result<Exposure, E> {
                s.parse().map_err(E::custom)
            }
            fn visit_f64<E: serde::de::Error>(self, v: f64) -> Result<Exposure, E> {
                Ok(Exposure::Ev(v))
            }
            fn visit_i64<E: serde::de::Error>(self, v: i64) -> Result<Exposure, E> {
                Ok(Exposure::Ev(v as f64))
            }
            fn visit_u64<E: serde::de::Error>(self, v: u64) -> Result<Exposure, E> {
                Ok(Exposure::Ev(v as f64))
            }
            fn visit_unit<E: serde::de::Error>(self) -> Result<Exposure, E> {
                Ok(Exposure::Auto)
            }
            fn visit_none<E: serde::de::Error>(self) -> Result<Exposure, E> {
                Ok(Exposure::Auto)
            }
        }
        d.deserialize_any(V)
    }
}

/// Tone curve from exposed radiance to display [0, 1].
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum ToneMap {
    /// Narkowicz 2015 ACES fit: x(2.51x + 0.03) / (x(2.43x + 0.59) + 0.14).
    #[default]
    Aces,
    /// x / (1 + x).
    Reinhard,
    /// min(x, 1): exposure alone decides.
    Clamp,
}

impl ToneMap {
    pub fn as_str(self) -> &'static str {
        match self {
            ToneMap::Aces => "aces",
            ToneMap::Reinhard => "reinhard",
            ToneMap::Clamp => "clamp",
        }
    }
}

/// Display transform for PNG.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Display {
    pub exposure: Exposure,
    pub tonemap: ToneMap,
}

impl Default for Display {
    fn default() -> Self {
        Display { exposure: Exposure::Auto, tonemap: ToneMap::Aces }
    }
}

/// The size and display transform a picture is made with.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct View {
    /// Pixels.
    pub width: usize,
    pub height: usize,
    pub display: Display,
}

/// One solved state of a scene seen through one view: what every format is encoded from.
pub struct Frame<'a> {
    /// The scene, the solve's per-element radiosity and its progress, as the report shows them.
    pub state: ReportInput<'a>,
    /// Whether `state.stop` is how the solve ended; while it runs, the report's `stop_reason` is
    /// `null` (the report type has no "not yet").
    pub finished: bool,
    /// Per element: radiosity plus the ambient term, W/m² (what pictures show).
    pub display: &'a [Radiosity],
    pub view: View,
    picture: OnceLock<LinearImage>,
}

impl<'a> Frame<'a> {
    pub fn new(state: ReportInput<'a>, finished: bool, display: &'a [Radiosity], view: View) -> Self {
        Frame { state, finished, display, view, picture: OnceLock::new() }
    }

    /// The picture of the view, rendered on first use and shared by every format that needs it.
    pub fn picture(&self) -> &LinearImage {
        self.picture.get_or_init(|| {
            self.state.prepared.render(self.state.model, self.display, Some((self.view.width, self.view.height)))
        })
    }
}

/// What the registry knows of one output format.
pub struct Spec {
    /// Its name under a job (`/v1/jobs/{id}/{file_name}`, and its stored file); the extension is the
    /// part after the last dot, which the CLI's `-o` dispatches on.
    pub file_name: &'static str,
    /// Its key in a job's `links` (part of the HTTP API).
    pub link: &'static str,
    pub media_type: &'static str,
    /// Whether it is a picture of the view: its bytes depend on the image size.
    pub sized: bool,
    /// Whether its bytes depend on the display transform (exposure and tone curve).
    pub displayed: bool,
    pub encode: fn(&Frame<'_>) -> Result<Vec<u8>, OutputError>,
}

/// An output format: a handle on its registry entry.
#[derive(Clone, Copy)]
pub struct Format(&'static Spec);

impl Format {
    pub const PNG: Format = Format(&Spec {
        file_name: "image.png",
        link: "image_png",
        media_type: "image/png",
        sized: true,
        displayed: true,
        encode: |s| encode_png(s.picture(), &s.view.display),
    });
    pub const EXR: Format = Format(&Spec {
        file_name: "image.exr",
        link: "image_exr",
        media_type: "image/x-exr",
        sized: true,
        displayed: false,
        encode: |s| encode_exr(s.picture()),
    });
    pub const REPORT: Format = Format(&Spec {
        file_name: "report.json",
        link: "report",
        media_type: "application/json",
        sized: false,
        displayed: false,
        encode: encode_report,
    });
    /// The solved mesh as binary glTF ([`crate::bake`]). It records the job's own display (the
    /// default PNG's exposure), so it takes no view of its own.
    pub const GLB: Format = Format(&Spec {
        file_name: "scene.glb",
        link: "scene_glb",
        media_type: "model/gltf-binary",
        sized: false,
        displayed: false,
        encode: crate::bake::encode_glb,
    });
    /// The registry: every format there is.
    pub const ALL: &'static [Format] = &[Format::PNG, Format::EXR, Format::REPORT, Format::GLB];

    /// From a file name's extension.
    pub fn from_path(path: &std::path::Path) -> Result<Format, OutputError> {
        let ext = path.extension().and_then(|e| e.to_str()).map(str::to_ascii_lowercase).unwrap_or_default();
        Format::ALL.iter().copied().find(|f| f.extension() == ext).ok_or(OutputError::UnknownFormat(ext))
    }

    pub fn spec(self) -> &'static Spec {
        self.0
    }

    pub fn file_name(self) -> &'static str {
        self.0.file_name
    }

    pub fn extension(self) -> &'static str {
        self.0.file_name.rsplit_once('.').map_or("", |(_, ext)| ext)
    }

    pub fn mime(self) -> &'static str {
        self.0.media_type
    }

    /// Whether two views that differ in size or display transform give different bytes.
    pub fn depends_on_view(self) -> bool {
        self.0.sized || self.0.displayed
    }

    pub fn encode(self, solved: &Frame<'_>) -> Result<Vec<u8>, OutputError> {
        (self.0.encode)(solved)
    }

    /// ".png, .exr, .json or .glb"
    fn extensions() -> String {
        let all: Vec<String> = Format::ALL.iter().map(|f| format!(".{}", f.extension())).collect();
        match all.split_last() {
            Some((last, rest)) if !rest.is_empty() => format!("{} or {last}", rest.join(", ")),
            _ => all.concat(),
        }
    }
}

impl PartialEq for Format {
    fn eq(&self, other: &Format) -> bool {
        self.0.file_name == other.0.file_name
    }
}

impl Eq for Format {}

impl std::hash::Hash for Format {
    fn hash<H: std::hash::Hasher>(&self, h: &mut H) {
        self.0.file_name.hash(h)
    }
}

impl std::fmt::Debug for Format {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.0.file_name)
    }
}

/// The report as pretty JSON; a running solve's `stop_reason` is `null`.
fn encode_report(s: &Frame<'_>) -> Result<Vec<u8>, OutputError> {
    let report = Report::build(&s.state);
    let json = if s.finished {
        serde_json::to_vec_pretty(&report)
    } else {
        serde_json::to_value(&report).and_then(|mut value| {
            value["stop_reason"] = serde_json::Value::Null;
            serde_json::to_vec_pretty(&value)
        })
    };
    json.map_err(|e| OutputError::Report(e.to_string()))
}

fn luminance(p: &[f32; 4]) -> f64 {
    0.2126 * f64::from(p[0]) + 0.7152 * f64::from(p[1]) + 0.0722 * f64::from(p[2])
}

/// The linear scale `exposure` stands for on this image.
pub fn exposure_scale(img: &LinearImage, exposure: Exposure) -> f64 {
    match exposure {
        Exposure::Ev(ev) => 2f64.powf(ev),
        Exposure::Auto => {
            // Log-average over covered pixels, luminance of the covered part only.
            const EPS: f64 = 1e-6;
            let mut sum = 0.0;
            let mut n = 0usize;
            for p in &img.pixels {
                if p[3] > 0.5 {
                    let l = luminance(p) / f64::from(p[3]);
                    sum += (l + EPS).ln();
                    n += 1;
                }
            }
            if n == 0 {
                return 1.0;
            }
            let avg = (sum / n as f64).exp();
            if avg > 10.0 * EPS {
                AUTO_EXPOSURE_KEY / avg
            } else {
                1.0
            }
        }
    }
}

impl ToneMap {
    pub fn apply(self, x: f64) -> f64 {
        let x = x.max(0.0);
        match self {
            ToneMap::Aces => (x * (2.51 * x + 0.03) / (x * (2.43 * x + 0.59) + 0.14)).clamp(0.0, 1.0),
            ToneMap::Reinhard => x / (1.0 + x),
            ToneMap::Clamp => x.min(1.0),
        }
    }
}

/// The sRGB transfer function (IEC 61966-2-1) from linear [0, 1].
pub fn srgb_encode(v: f64) -> f64 {
    let v = v.clamp(0.0, 1.0);
    if v <= 0.003_130_8 {
        12.92 * v
    } else {
        1.055 * v.powf(1.0 / 2.4) - 0.055
    }
}

/// 8-bit sRGB pixels after exposure and tone mapping (row-major RGB).
pub fn to_display_rgb8(img: &LinearImage, display: &Display) -> Vec<u8> {
    let k = exposure_scale(img, display.exposure);
    let mut out = Vec::with_capacity(img.pixels.len() * 3);
    for p in &img.pixels {
        for &c in &p[..3] {
            let v = srgb_encode(display.tonemap.apply(f64::from(c) * k));
            out.push((v * 255.0 + 0.5) as u8);
        }
    }
    out
}

/// Encodes a PNG (8-bit sRGB, opaque).
pub fn encode_png(img: &LinearImage, display: &Display) -> Result<Vec<u8>, OutputError> {
    use image::ImageEncoder;
    let rgb = to_display_rgb8(img, display);
    let mut buf = Vec::new();
    image::codecs::png::PngEncoder::new(&mut buf)
        .write_image(&rgb, img.width as u32, img.height as u32, image::ExtendedColorType::Rgb8)
        .map_err(|e| OutputError::Png(e.to_string()))?;
    Ok(buf)
}

/// Encodes an OpenEXR file: f32 RGBA (linear radiance, coverage), ZIP compression.
pub fn encode_exr(img: &LinearImage) -> Result<Vec<u8>, OutputError> {
    use exr::prelude::*;
    let w = img.width;
    let mut attrs = LayerAttributes::named("");
    attrs.software_name = Some(Text::from("hemirad"));
    attrs.comments = Some(Text::from("linear RGB radiance (W m^-2 sr^-1); A = pixel coverage"));
    let layer = Layer::new(
        (img.width, img.height),
        attrs,
        Encoding::SMALL_LOSSLESS,
        SpecificChannels::rgba(|pos: Vec2<usize>| {
            let p = img.pixels[pos.y() * w + pos.x()];
            (p[0], p[1], p[2], p[3])
        }),
    );
    let mut cursor = Cursor::new(Vec::new());
    Image::from_layer(layer).write().to_buffered(&mut cursor).map_err(|e| OutputError::Exr(e.to_string()))?;
    Ok(cursor.into_inner())
}

/// Reads the first layer's R, G, B (and A, 1 when absent) of an EXR, any compression: for tests
/// and comparisons with other renderers' output.
pub fn decode_exr(bytes: &[u8]) -> Result<LinearImage, OutputError> {
    use exr::prelude::*;
    let img = exr::prelude::read()
        .no_deep_data()
        .largest_resolution_level()
        .specific_channels()
        .required("R")
        .required("G")
        .required("B")
        .optional("A", 1.0f32)
        .collect_pixels(
            |res, _| LinearImage {
                width: res.width(),
                height: res.height(),
                pixels: vec![[0.0; 4]; res.width() * res.height()],
            },
            |img: &mut LinearImage, pos: Vec2<usize>, (r, g, b, a): (f32, f32, f32, f32)| {
                let w = img.width;
                img.pixels[pos.y() * w + pos.x()] = [r, g, b, a];
            },
        )
        .first_valid_layer()
        .all_attributes()
        .from_buffered(Cursor::new(bytes))
        .map_err(|e| OutputError::Exr(e.to_string()))?;
    Ok(img.layer_data.channel_data.pixels)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn img(v: f32) -> LinearImage {
        LinearImage { width: 3, height: 2, pixels: vec![[v, v * 0.5, v * 0.25, 1.0]; 6] }
    }

    #[test]
    fn srgb_endpoints_and_knee() {
        assert_eq!(srgb_encode(0.0), 0.0);
        assert!((srgb_encode(1.0) - 1.0).abs() < 1e-12);
        // Continuous at the knee.
        let a = 12.92 * 0.003_130_8;
        let b = 1.055 * 0.003_130_8f64.powf(1.0 / 2.4) - 0.055;
        assert!((a - b).abs() < 1e-6);
        assert!((srgb_encode(0.18) - 0.4614).abs() < 1e-3);
    }

    #[test]
    fn tone_curves_are_monotone_and_bounded() {
        for tm in [ToneMap::Aces, ToneMap::Reinhard, ToneMap::Clamp] {
            let mut last = -1.0;
            for i in 0..1000 {
                let y = tm.apply(i as f64 * 0.05);
                assert!((0.0..=1.0).contains(&y) && y >= last, "{tm:?}");
                last = y;
            }
        }
    }

    #[test]
    fn auto_exposure_maps_log_average_to_middle_grey() {
        let i = img(2.0);
        let k = exposure_scale(&i, Exposure::Auto);
        let lum = 0.2126 * 2.0 + 0.7152 * 1.0 + 0.0722 * 0.5;
        assert!((k * lum - AUTO_EXPOSURE_KEY).abs() < 1e-4);
        assert_eq!(exposure_scale(&i, Exposure::Ev(1.0)), 2.0);
    }

    #[test]
    fn the_registry_names_each_format_once_and_dispatches_on_extensions() {
        use std::collections::HashSet;
        let all = Format::ALL;
        for key in [|f: &Format| f.file_name(), |f: &Format| f.spec().link, |f: &Format| f.extension()] {
            assert_eq!(all.iter().map(key).collect::<HashSet<_>>().len(), all.len());
        }
        for &f in all {
            assert_eq!(
                Format::from_path(std::path::Path::new(&format!("a/b.{}", f.extension().to_uppercase()))).unwrap(),
                f
            );
        }
        let e = Format::from_path(std::path::Path::new("x.tiff")).unwrap_err().to_string();
        assert!(e.contains("\"tiff\"") && e.contains(".png, .exr, .json or .glb"), "{e}");
    }

    #[test]
    fn exr_round_trips_and_png_decodes() {
        let mut i = img(3.5);
        i.pixels[4] = [0.0, 1e-8, 123.25, 0.5];
        let exr = encode_exr(&i).unwrap();
        let back = decode_exr(&exr).unwrap();
        assert_eq!(back, i);
        let png = encode_png(&i, &Display::default()).unwrap();
        let d = image::load_from_memory(&png).unwrap().to_rgb8();
        assert_eq!((d.width(), d.height()), (3, 2));
    }
}
