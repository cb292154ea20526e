//! glTF 2.0 (`.gltf` and `.glb`) → [`Scene`].
//!
//! The gltf crate parses and validates the JSON; everything that touches bytes is checked here first,
//! because gltf 1.4.1 trusts its input in places (docs/references.md §7): buffers are resolved by our own
//! code ([`super::uri`]), every accessor's extent is bounds-checked with overflow-checked arithmetic
//! before the crate's reader sees it, index values are checked against the vertex count, and the node
//! graph is walked iteratively with a visited set (a cycle passes the crate's validation). The whole
//! import additionally runs under `catch_unwind`, so a panic left in the crate becomes an error.

use super::texture::{Texture, TextureRef, Wrap};
use super::uri::{self, Resolve, Target};
use super::{
    Camera, Material, MaterialTextures, Named, Projection, Scene, SceneError, SceneStats, Surface, SurfaceSource,
    MAX_REFLECTANCE,
};
use crate::color::{Radiance, Rgb};
use glam::{DMat3, DMat4, DQuat, DVec3, Vec3};
use gltf::accessor::{DataType, Dimensions};
use gltf::mesh::Mode;
use std::collections::HashMap;
use std::path::Path;

/// Caps that keep a hostile or accidental file from exhausting memory. All are checked against the
/// sizes the file declares, before the data is allocated.
#[derive(Clone, Debug)]
pub struct ImportLimits {
    /// Largest scene or buffer file accepted, bytes.
    pub max_file_bytes: u64,
    /// Triangles in the scene as instanced by its nodes.
    pub max_triangles: u64,
    /// Vertices read, summed over every instance of every primitive. A vertex array need not be
    /// backed by bytes (a sparse accessor without a bufferView is all zeros, however long), and an
    /// instanced mesh is read once per node, so this is checked from the declared counts.
    pub max_vertices: u64,
    /// Node instances visited in the scene graph.
    pub max_nodes: usize,
    /// Deepest node nesting accepted.
    pub max_depth: usize,
    /// Camera instances.
    pub max_cameras: usize,
    /// Pixels of any one texture image (checked from its header, before decoding).
    pub max_texture_pixels: u64,
    /// Pixels of all decoded textures together: a few kilobytes of PNG can declare millions of
    /// pixels, so many small images could otherwise each decode up to `max_texture_pixels`.
    pub max_total_texture_pixels: u64,
}

impl Default for ImportLimits {
    fn default() -> Self {
        ImportLimits {
            max_file_bytes: 2 << 30,
            max_triangles: 20_000_000,
            max_vertices: 60_000_000,
            max_nodes: 1_000_000,
            max_depth: 256,
            max_cameras: 1024,
            max_texture_pixels: 64 << 20,
            max_total_texture_pixels: 128 << 20,
        }
    }
}

/// Reads a `.gltf` or `.glb` file; relative URIs resolve only inside the file's folder.
pub fn load_file(path: &Path, limits: &ImportLimits) -> Result<Scene, SceneError> {
    let label = path.display().to_string();
    let io_err = |source| SceneError::Io { path: label.clone(), source };
    let meta = std::fs::metadata(path).map_err(io_err)?;
    if meta.len() > limits.max_file_bytes {
        return Err(SceneError::TooLarge {
            file: label,
            what: "the file size in bytes".into(),
            actual: meta.len(),
            limit: limits.max_file_bytes,
        });
    }
    let bytes = std::fs::read(path).map_err(io_err)?;
    let folder = match path.parent() {
        Some(p) if !p.as_os_str().is_empty() => p.to_path_buf(),
        _ => std::path::PathBuf::from("."),
    };
    let resolver = super::DirResolver::new(&folder).map_err(io_err)?;
    let name = path.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or(label);
    load_slice(&bytes, &resolver, &name, limits)
}

/// Reads glTF from bytes. `file` names the input in errors; external URIs go through `resolver`.
pub fn load_slice(
    bytes: &[u8],
    resolver: &dyn Resolve,
    file: &str,
    limits: &ImportLimits,
) -> Result<Scene, SceneError> {
    load_slice_until(bytes, resolver, file, limits, &crate::cancel::never)
}

/// [`load_slice`], stopping with [`SceneError::Cancelled`] once `interrupted` says so (polled for
/// every node and primitive).
pub fn load_slice_until(
    bytes: &[u8],
    resolver: &dyn Resolve,
    file: &str,
    limits: &ImportLimits,
    interrupted: crate::cancel::Interrupt<'_>,
) -> Result<Scene, SceneError> {
    let run = || import(bytes, resolver, file, limits, interrupted);
    match std::panic::catch_unwind(std::panic::AssertUnwindSafe(run)) {
        Ok(result) => result,
        Err(panic) => {
            let reason = panic
                .downcast_ref::<&str>()
                .map(|s| (*s).to_owned())
                .or_else(|| panic.downcast_ref::<String>().cloned())
                .unwrap_or_else(|| "unknown panic".to_owned());
            Err(SceneError::ReaderPanic { file: file.to_owned(), reason })
        }
    }
}

/// Extensions we read, or may ignore without changing what a diffuse renderer shows.
const SUPPORTED_REQUIRED: &[&str] =
    &["KHR_materials_emissive_strength", "KHR_texture_transform", "KHR_lights_punctual"];

fn import(
    bytes: &[u8],
    resolver: &dyn Resolve,
    file: &str,
    limits: &ImportLimits,
    interrupted: crate::cancel::Interrupt<'_>,
) -> Result<Scene, SceneError> {
    if bytes.is_empty() {
        return Err(SceneError::Parse { file: file.into(), reason: "the file is empty".into() });
    }
    if bytes.starts_with(b"glTF") {
        check_glb_framing(bytes).map_err(|reason| SceneError::Parse { file: file.into(), reason })?;
    }
    let gltf = gltf::Gltf::from_slice_without_validation(bytes)
        .map_err(|e| SceneError::Parse { file: file.into(), reason: e.to_string() })?;
    let doc = &gltf.document;
    validate(doc, file)?;
    for ext in doc.extensions_required() {
        if !SUPPORTED_REQUIRED.contains(&ext) {
            return Err(SceneError::Unsupported {
                file: file.into(),
                reason: format!("the file requires extension {ext}, which hemirad does not support"),
            });
        }
    }

    let scene_def = doc
        .default_scene()
        .or_else(|| doc.scenes().next())
        .ok_or_else(|| SceneError::Invalid(format!("{file}: the file defines no scene")))?;

    let mut ctx = Importer {
        file,
        limits,
        buffers: vec![None; doc.buffers().count()],
        blob: gltf.blob.as_deref(),
        resolver,
        interrupted,
        scene: Scene::new(),
        material_map: HashMap::new(),
        texture_map: HashMap::new(),
        material_warnings: Vec::new(),
        dropped_normals: 0,
        vertices: 0,
        texture_pixels: 0,
        ignored: Ignored::default(),
    };

    // Depth-first walk of the node forest with an explicit stack: no recursion to overflow, and a
    // visited mark so a cyclic or shared node is an error rather than a hang.
    let mut visited = vec![false; doc.nodes().count()];
    let mut stack: Vec<(gltf::Node, DMat4, usize)> = scene_def.nodes().map(|n| (n, DMat4::IDENTITY, 0)).collect();
    stack.reverse();
    let mut instances = 0usize;
    while let Some((node, parent, depth)) = stack.pop() {
        if interrupted() {
            return Err(SceneError::Cancelled { file: file.into() });
        }
        let named = Named { index: node.index(), name: node.name().map(str::to_owned) };
        if std::mem::replace(&mut visited[node.index()], true) {
            return Err(SceneError::Node {
                file: file.into(),
                node: named.to_string(),
                reason: "is reached twice in the scene graph (a cycle, or a node with two parents)".into(),
            });
        }
        if depth > limits.max_depth {
            return Err(SceneError::TooLarge {
                file: file.into(),
                what: "the node nesting depth".into(),
                actual: depth as u64,
                limit: limits.max_depth as u64,
            });
        }
        instances += 1;
        if instances > limits.max_nodes {
            return Err(SceneError::TooLarge {
                file: file.into(),
                what: "the number of nodes in the scene".into(),
                actual: instances as u64,
                limit: limits.max_nodes as u64,
            });
        }
        let world = parent * local_matrix(&node, file, &named)?;
        if let Some(mesh) = node.mesh() {
            if node.skin().is_some() {
                ctx.ignored.skins += 1;
            }
            ctx.mesh(&named, &mesh, &world)?;
        }
        if let Some(cam) = node.camera() {
            ctx.camera(&named, &cam, &world)?;
        }
        if let Some(light) = node.light() {
            ctx.light(&named, &light, &world);
        }
        for child in node.children().collect::<Vec<_>>().into_iter().rev() {
            stack.push((child, world, depth + 1));
        }
    }
    if doc.animations().next().is_some() {
        ctx.ignored.animations = true;
    }
    ctx.finish()
}

/// Checks a GLB's header and chunk lengths before the gltf crate splits it: 1.4.1 subtracts the
/// 12-byte header from the declared length unchecked (an overflow panic where overflow checks are
/// on), and its own errors do not say which length is wrong.
fn check_glb_framing(bytes: &[u8]) -> Result<(), String> {
    let word = |at: usize| bytes.get(at..at + 4).map(|w| u32::from_le_bytes([w[0], w[1], w[2], w[3]]));
    let (Some(version), Some(total)) = (word(4), word(8)) else {
        return Err(format!("the GLB header is cut short ({} of 12 bytes)", bytes.len()));
    };
    if version != 2 {
        return Err(format!("GLB version {version}; only version 2 is glTF 2.0"));
    }
    if total < 12 {
        return Err(format!(
            "the GLB header declares a total length of {total} bytes, less than the header itself (12)"
        ));
    }
    if total as usize > bytes.len() {
        return Err(format!("the GLB header declares {total} bytes, but the file has {}", bytes.len()));
    }
    let mut at = 12;
    for (k, want) in [b"JSON", b"BIN\0"].into_iter().enumerate() {
        if k == 1 && at >= bytes.len() {
            break; // the BIN chunk is optional
        }
        let name = if k == 0 { "JSON" } else { "BIN" };
        let (Some(len), Some(ty)) = (word(at), bytes.get(at + 4..at + 8)) else {
            return Err(format!("the GLB's {name} chunk header is cut short"));
        };
        if ty != want {
            return Err(format!("the GLB's chunk {k} is of type {:?}, not {name}", String::from_utf8_lossy(ty)));
        }
        let left = bytes.len() - (at + 8);
        if len as usize > left {
            return Err(format!("the GLB's {name} chunk declares {len} bytes, but only {left} follow"));
        }
        at += 8 + len as usize;
    }
    Ok(())
}

/// The gltf crate's schema validation, after the checks it needs and lacks. In 1.4.1 its primitive
/// hook looks up the POSITION accessor by an index it has not checked yet (a panic on
/// `"POSITION": 7` with fewer accessors), so references the hooks follow are checked here first;
/// and `Image::source` unwraps a `mimeType` (required with a bufferView) and a `uri` (required
/// without one) that validation never asks for.
fn validate(doc: &gltf::Document, file: &str) -> Result<(), SceneError> {
    use gltf::json::validation::{Checked, Validate};
    let root = doc.as_json();
    let mut errors = Vec::new();
    for (m, mesh) in root.meshes.iter().enumerate() {
        for (p, prim) in mesh.primitives.iter().enumerate() {
            let position = prim.attributes.get(&Checked::Valid(gltf::json::mesh::Semantic::Positions));
            if let Some(index) = position.filter(|i| i.value() >= root.accessors.len()) {
                errors.push(format!(
                    "meshes[{m}].primitives[{p}].attributes[\"POSITION\"]: accessor {} does not exist ({} accessors)",
                    index.value(),
                    root.accessors.len()
                ));
            }
        }
    }
    for (i, image) in root.images.iter().enumerate() {
        match (&image.buffer_view, &image.uri, &image.mime_type) {
            (Some(_), _, Some(_)) | (None, Some(_), _) => {}
            (Some(_), _, None) => errors.push(format!("images[{i}].mimeType: Missing (required with a bufferView)")),
            (None, None, _) => errors.push(format!("images[{i}]: has neither a uri nor a bufferView")),
        }
    }
    if errors.is_empty() {
        root.validate(root, gltf::json::Path::new, &mut |path, err| errors.push(format!("{}: {err}", path())));
    }
    if errors.is_empty() {
        return Ok(());
    }
    // Name unsupported required extensions plainly; the crate only says "Unsupported".
    if let Some(ext) = doc.extensions_required().find(|x| !SUPPORTED_REQUIRED.contains(x)) {
        return Err(SceneError::Unsupported {
            file: file.into(),
            reason: format!("the file requires extension {ext}, which hemirad does not support"),
        });
    }
    Err(SceneError::Validation { file: file.into(), errors })
}

fn local_matrix(node: &gltf::Node, file: &str, named: &Named) -> Result<DMat4, SceneError> {
    let m = match node.transform() {
        gltf::scene::Transform::Matrix { matrix } => DMat4::from_cols_array_2d(&matrix.map(|c| c.map(f64::from))),
        gltf::scene::Transform::Decomposed { translation, rotation, scale } => {
            let q = DQuat::from_array(rotation.map(f64::from));
            let q = if q.length_squared() > 0.0 { q.normalize() } else { DQuat::IDENTITY };
            DMat4::from_scale_rotation_translation(
                DVec3::from_array(scale.map(f64::from)),
                q,
                DVec3::from_array(translation.map(f64::from)),
            )
        }
    };
    if !m.is_finite() {
        return Err(SceneError::Node {
            file: file.into(),
            node: named.to_string(),
            reason: "its transform has non-finite values".into(),
        });
    }
    Ok(m)
}

#[derive(Default)]
struct Ignored {
    skins: usize,
    animations: bool,
    morph_targets: usize,
    skipped_points_lines: usize,
    orthographic_yfov_bad: usize,
}

struct Importer<'a> {
    file: &'a str,
    limits: &'a ImportLimits,
    buffers: Vec<Option<Vec<u8>>>,
    blob: Option<&'a [u8]>,
    resolver: &'a dyn Resolve,
    /// Polled for every node and primitive.
    interrupted: crate::cancel::Interrupt<'a>,
    scene: Scene,
    /// glTF material index (None = default) → scene material index.
    material_map: HashMap<Option<usize>, usize>,
    /// glTF image index → scene texture index.
    texture_map: HashMap<usize, usize>,
    material_warnings: Vec<String>,
    dropped_normals: usize,
    /// Vertices read so far (every instance counts), against `max_vertices`.
    vertices: u64,
    /// Pixels of the textures decoded so far, against `max_total_texture_pixels`.
    texture_pixels: u64,
    ignored: Ignored,
}

/// What an accessor must hold to be read as a given attribute.
#[derive(Clone, Copy)]
enum Expect {
    Vec3F32,
    Index,
    /// Texture coordinates: float, or normalised unsigned byte/short.
    Uv,
}

/// Where one instance of a mesh goes: its node's world matrix (metres), the matrix its normals
/// take (the inverse transpose, so they stay perpendicular to a non-uniformly scaled surface), and
/// whether it mirrors.
struct Placement {
    world: DMat4,
    normals: DMat3,
    /// A mirroring transform turns counter-clockwise triangles clockwise (glTF spec §3.7.4).
    flip: bool,
}

impl Placement {
    fn new(world: &DMat4) -> Self {
        Placement {
            world: *world,
            normals: DMat3::from_mat4(*world).inverse().transpose(),
            flip: world.determinant() < 0.0,
        }
    }

    /// A file position in world space.
    fn point(&self, p: [f32; 3]) -> Vec3 {
        self.world.transform_point3(DVec3::from_array(p.map(f64::from))).as_vec3()
    }

    /// A file normal in world space, unit length (zero if the transform collapses it).
    fn normal(&self, n: [f32; 3]) -> Vec3 {
        (self.normals * DVec3::from_array(n.map(f64::from))).normalize_or_zero().as_vec3()
    }

    /// `triangles` counter-clockwise in world space (the file's winding, swapped under a mirror).
    fn wound(&self, mut triangles: Vec<[u32; 3]>) -> Vec<[u32; 3]> {
        if self.flip {
            for t in &mut triangles {
                t.swap(1, 2);
            }
        }
        triangles
    }
}

/// A triangle primitive's accessors after [`Importer::check_primitive`]: each can be read without
/// running off its buffer, and its counts are within the limits.
struct CheckedPrimitive<'d> {
    positions: gltf::Accessor<'d>,
    indices: Option<gltf::Accessor<'d>>,
    vertex_count: usize,
    /// NORMAL is present and readable (one per vertex, VEC3 float, inside its buffer).
    normals: bool,
}

/// A primitive's place in the file, for its errors.
struct PrimitiveAt<'a> {
    file: &'a str,
    location: String,
}

impl PrimitiveAt<'_> {
    fn primitive(&self, reason: &str) -> SceneError {
        SceneError::Primitive { file: self.file.into(), location: self.location.clone(), reason: reason.into() }
    }

    fn accessor(&self, acc: &gltf::Accessor, reason: String) -> SceneError {
        SceneError::Accessor {
            file: self.file.into(),
            location: self.location.clone(),
            accessor: accessor_label(acc),
            reason,
        }
    }
}

/// The bytes of each resolved buffer, as the gltf crate's reader asks for them.
fn buffer_data<'s>(buffers: &'s [Option<Vec<u8>>]) -> impl Clone + for<'d> Fn(gltf::Buffer<'d>) -> Option<&'s [u8]> {
    move |b| buffers.get(b.index()).and_then(|d| d.as_deref())
}

impl<'a> Importer<'a> {
    fn err_buffer(&self, buffer: &gltf::Buffer, reason: String) -> SceneError {
        SceneError::Buffer { file: self.file.into(), buffer: buffer_label(buffer), reason }
    }

    /// Makes sure buffer `i` is resolved and long enough; returns nothing, fills the cache.
    fn load_buffer(&mut self, buffer: &gltf::Buffer) -> Result<(), SceneError> {
        let i = buffer.index();
        if self.buffers[i].is_some() {
            return Ok(());
        }
        let declared = buffer.length() as u64;
        if declared > self.limits.max_file_bytes {
            return Err(SceneError::TooLarge {
                file: self.file.into(),
                what: format!("buffer {}'s byteLength", buffer_label(buffer)),
                actual: declared,
                limit: self.limits.max_file_bytes,
            });
        }
        let data = match buffer.source() {
            gltf::buffer::Source::Bin => match self.blob {
                Some(b) => b.to_vec(),
                None => return Err(self.err_buffer(buffer, "refers to the GLB binary chunk, which is missing".into())),
            },
            gltf::buffer::Source::Uri(u) => {
                let target = uri::parse(u, self.limits.max_file_bytes).map_err(|reason| SceneError::Uri {
                    file: self.file.into(),
                    what: format!("buffer {}", buffer_label(buffer)),
                    uri: u.into(),
                    reason,
                })?;
                match target {
                    Target::Data(d) => d,
                    Target::Relative(p) => {
                        self.resolver.fetch(&p, self.limits.max_file_bytes).map_err(|reason| SceneError::Uri {
                            file: self.file.into(),
                            what: format!("buffer {}", buffer_label(buffer)),
                            uri: u.into(),
                            reason,
                        })?
                    }
                }
            }
        };
        if (data.len() as u64) < declared {
            return Err(self.err_buffer(
                buffer,
                format!("holds {} bytes but declares byteLength {declared} (truncated?)", data.len()),
            ));
        }
        self.buffers[i] = Some(data);
        Ok(())
    }

    /// Resolves every buffer an accessor reads (its view and any sparse views).
    fn load_accessor_buffers(&mut self, a: &gltf::Accessor) -> Result<(), SceneError> {
        if let Some(v) = a.view() {
            self.load_buffer(&v.buffer())?;
        }
        if let Some(s) = a.sparse() {
            self.load_buffer(&s.indices().view().buffer())?;
            self.load_buffer(&s.values().view().buffer())?;
        }
        Ok(())
    }

    /// Bounds-checks one buffer view range against its (already loaded) buffer.
    fn check_view(&self, view: &gltf::buffer::View, needed_end: usize, what: &str) -> Result<(), String> {
        let buffer = view.buffer();
        let data_len = self.buffers[buffer.index()].as_ref().map_or(0, Vec::len);
        let view_end = view.offset().checked_add(view.length()).ok_or("bufferView range overflows")?;
        if view_end > data_len {
            return Err(format!(
                "bufferView {} ends at byte {view_end}, past the end of its buffer ({data_len} bytes)",
                view.index()
            ));
        }
        if needed_end > view.length() {
            return Err(format!(
                "{what} needs {needed_end} bytes of bufferView {}, which has {}",
                view.index(),
                view.length()
            ));
        }
        Ok(())
    }

    /// Checks that an accessor can be read as `expect` without the reader running off its buffer.
    fn check_accessor(&self, a: &gltf::Accessor, expect: Expect) -> Result<(), String> {
        let type_ok = match expect {
            Expect::Vec3F32 => a.data_type() == DataType::F32 && a.dimensions() == Dimensions::Vec3,
            Expect::Index => {
                matches!(a.data_type(), DataType::U8 | DataType::U16 | DataType::U32)
                    && a.dimensions() == Dimensions::Scalar
            }
            Expect::Uv => {
                a.dimensions() == Dimensions::Vec2
                    && (a.data_type() == DataType::F32
                        || (a.normalized() && matches!(a.data_type(), DataType::U8 | DataType::U16)))
            }
        };
        if !type_ok {
            return Err(format!("has type {:?} {:?}, which this attribute cannot use", a.dimensions(), a.data_type()));
        }
        let count = a.count();
        if count == 0 {
            return Err("is empty (count 0)".into());
        }
        let elem = a.size();
        let extent = |offset: usize, stride: usize, n: usize| -> Option<usize> {
            stride.checked_mul(n - 1)?.checked_add(elem)?.checked_add(offset)
        };
        match a.view() {
            Some(view) => {
                let stride = view.stride().unwrap_or(elem);
                if stride < elem {
                    return Err(format!(
                        "bufferView {} has byteStride {stride}, smaller than one element ({elem} bytes)",
                        view.index()
                    ));
                }
                let end = extent(a.offset(), stride, count).ok_or("byte range overflows")?;
                self.check_view(&view, end, "the accessor")?;
            }
            None if a.sparse().is_none() => {
                return Err("has no bufferView and no sparse values (all zeros), which hemirad cannot use here".into());
            }
            None => {}
        }
        if let Some(sparse) = a.sparse() {
            let n = sparse.count();
            if n == 0 || n > count {
                return Err(format!("has {n} sparse values for {count} elements"));
            }
            let idx = sparse.indices();
            let isz = idx.index_type().size();
            let iview = idx.view();
            let iend = isz.checked_mul(n).and_then(|b| b.checked_add(idx.offset())).ok_or("sparse range overflows")?;
            self.check_view(&iview, iend, "the sparse indices")?;
            let vals = sparse.values();
            let vview = vals.view();
            let vend =
                elem.checked_mul(n).and_then(|b| b.checked_add(vals.offset())).ok_or("sparse range overflows")?;
            self.check_view(&vview, vend, "the sparse values")?;
        }
        Ok(())
    }

    fn material(&mut self, m: &gltf::Material) -> Result<usize, SceneError> {
        if let Some(&i) = self.material_map.get(&m.index()) {
            return Ok(i);
        }
        let mat = match m.index() {
            None => Material::gltf_default(),
            Some(index) => {
                let named = Named { index, name: m.name().map(str::to_owned) };
                let pbr = m.pbr_metallic_roughness();
                let base = pbr.base_color_factor();
                let raw = Rgb::from_f32([base[0], base[1], base[2]]);
                if !raw.is_finite() {
                    return Err(SceneError::Invalid(format!(
                        "{}: material {named}: baseColorFactor is not finite",
                        self.file
                    )));
                }
                let reflectance = raw.clamp(0.0, MAX_REFLECTANCE);
                // A white factor times a texture is how most textured materials are written; the cap
                // is invisible there, so only untextured (uniform) or out-of-range factors warn.
                let textured = pbr.base_color_texture().is_some();
                if raw.max_channel() > 1.0
                    || raw.min_channel() < 0.0
                    || (!textured && raw.max_channel() > MAX_REFLECTANCE)
                {
                    self.material_warnings.push(format!(
                        "material {named}: baseColorFactor {:?} clamped to [0, {MAX_REFLECTANCE}] (a reflectance of 1 absorbs nothing and never converges in a closed room)",
                        raw.to_f32()
                    ));
                }
                let strength = f64::from(m.emissive_strength().unwrap_or(1.0));
                let emission = Rgb::from_f32(m.emissive_factor()) * strength;
                if !emission.is_finite() || emission.min_channel() < 0.0 {
                    return Err(SceneError::Invalid(format!(
                        "{}: material {named}: emission {:?} must be finite and non-negative",
                        self.file,
                        emission.to_f32()
                    )));
                }
                let base_color =
                    pbr.base_color_texture().and_then(|info| self.texture_ref(&named, "baseColorTexture", &info));
                let emissive = m.emissive_texture().and_then(|info| self.texture_ref(&named, "emissiveTexture", &info));
                Material {
                    source: Some(named),
                    reflectance,
                    emission: Radiance(emission),
                    double_sided: m.double_sided(),
                    textures: MaterialTextures { base_color, emissive },
                }
            }
        };
        let i = self.scene.add_material(mat);
        self.material_map.insert(m.index(), i);
        Ok(i)
    }

    /// The scene texture for a material's texture slot, decoding its image once. A texture that
    /// cannot be used is a warning (the factor alone applies), not an error.
    fn texture_ref(&mut self, material: &Named, slot: &str, info: &gltf::texture::Info) -> Option<TextureRef> {
        let texture = info.texture();
        let image = texture.source();
        let index = match self.texture_map.get(&image.index()) {
            Some(&i) => i,
            None => match self.decode_image(&image) {
                Ok(t) => {
                    self.scene.textures.push(t);
                    let i = self.scene.textures.len() - 1;
                    self.texture_map.insert(image.index(), i);
                    i
                }
                Err(reason) => {
                    self.material_warnings.push(format!(
                        "material {material}: {slot} (image {}) cannot be used, its factor alone applies: {reason}",
                        image.index()
                    ));
                    return None;
                }
            },
        };
        let sampler = texture.sampler();
        let wrap = |m: gltf::texture::WrappingMode| match m {
            gltf::texture::WrappingMode::ClampToEdge => Wrap::Clamp,
            gltf::texture::WrappingMode::MirroredRepeat => Wrap::Mirror,
            gltf::texture::WrappingMode::Repeat => Wrap::Repeat,
        };
        let (transform, texcoord) = match info.texture_transform() {
            Some(t) => (
                TextureRef::transform_from(t.offset(), t.rotation(), t.scale()),
                t.tex_coord().unwrap_or(info.tex_coord()),
            ),
            None => (TextureRef::IDENTITY, info.tex_coord()),
        };
        if texcoord > 1 || !transform.iter().flatten().all(|v| v.is_finite()) {
            self.material_warnings.push(format!(
                "material {material}: {slot} uses TEXCOORD_{texcoord} or a non-finite transform; its factor alone applies"
            ));
            return None;
        }
        Some(TextureRef { texture: index, texcoord, wrap: [wrap(sampler.wrap_s()), wrap(sampler.wrap_t())], transform })
    }

    /// Finds and decodes an image's bytes (a buffer view, a data: URI or a file beside the scene).
    fn decode_image(&mut self, image: &gltf::image::Image) -> Result<Texture, String> {
        let bytes = match image.source() {
            gltf::image::Source::View { view, .. } => {
                let buffer = view.buffer();
                self.load_buffer(&buffer).map_err(|e| e.to_string())?;
                let data = self.buffers[buffer.index()].as_deref().unwrap_or(&[]);
                let end = view.offset().checked_add(view.length()).ok_or("bufferView range overflows")?;
                data.get(view.offset()..end).ok_or("the image's bufferView runs past its buffer")?.to_vec()
            }
            gltf::image::Source::Uri { uri, .. } => match uri::parse(uri, self.limits.max_file_bytes)? {
                Target::Data(d) => d,
                Target::Relative(p) => self.resolver.fetch(&p, self.limits.max_file_bytes)?,
            },
        };
        let (w, h) = Texture::dimensions(&bytes)?;
        let pixels = u64::from(w) * u64::from(h);
        let total = self.texture_pixels.saturating_add(pixels);
        if pixels <= self.limits.max_texture_pixels && total > self.limits.max_total_texture_pixels {
            return Err(format!(
                "the image is {w}×{h}, and with the textures before it that makes {total} pixels, more than the limit of {} for all textures together",
                self.limits.max_total_texture_pixels
            ));
        }
        let texture = Texture::decode(&bytes, self.limits.max_texture_pixels)?;
        self.texture_pixels = total;
        Ok(texture)
    }

    /// Adds one surface per triangle primitive of `mesh`, instanced by `node` at `world`; point and
    /// line primitives are counted and skipped.
    fn mesh(&mut self, node: &Named, mesh: &gltf::Mesh, world: &DMat4) -> Result<(), SceneError> {
        let mesh_named = Named { index: mesh.index(), name: mesh.name().map(str::to_owned) };
        if mesh.weights().is_some_and(|w| w.iter().any(|&x| x != 0.0)) {
            self.ignored.morph_targets += 1;
        }
        let placement = Placement::new(world);
        for prim in mesh.primitives() {
            if (self.interrupted)() {
                return Err(SceneError::Cancelled { file: self.file.into() });
            }
            if matches!(prim.mode(), Mode::Points | Mode::Lines | Mode::LineLoop | Mode::LineStrip) {
                self.ignored.skipped_points_lines += 1;
                continue;
            }
            let source =
                SurfaceSource { node: Some(node.clone()), mesh: Some(mesh_named.clone()), primitive: prim.index() };
            let surface = self.surface(&prim, source, &placement)?;
            self.scene.surfaces.push(surface);
        }
        Ok(())
    }

    /// One triangle primitive as a world-space surface: its geometry's accessors checked and counted
    /// against the limits before any of them is read, its material resolved, then positions,
    /// normals, triangles and the texture coordinates the material samples read in that order.
    fn surface(
        &mut self,
        prim: &gltf::Primitive,
        source: SurfaceSource,
        placement: &Placement,
    ) -> Result<Surface, SceneError> {
        let at = PrimitiveAt { file: self.file, location: source.to_string() };
        let checked = self.check_primitive(prim, &at)?;
        let material = self.material(&prim.material())?;
        let positions = self.read_positions(prim, &checked, placement, &at)?;
        let normals = if checked.normals { self.read_normals(prim, checked.vertex_count, placement) } else { None };
        let corners = self.read_corners(prim, &checked, &at)?;
        let triangles = placement.wound(assemble(prim.mode(), &corners));
        self.scene.stats.triangles += triangles.len();
        let uvs = self.read_tex_coords(prim, material, checked.vertex_count, &at.location);
        Ok(Surface { source, material, positions, normals, triangles, uvs })
    }

    /// Resolves and bounds-checks what a triangle primitive reads (POSITION, its indices, NORMAL)
    /// and counts its vertices and triangles against the limits. Counts come from the declared
    /// sizes, before anything is read: a sparse or instanced vertex array costs no bytes of its own.
    fn check_primitive<'d>(
        &mut self,
        prim: &gltf::Primitive<'d>,
        at: &PrimitiveAt,
    ) -> Result<CheckedPrimitive<'d>, SceneError> {
        let Some(positions) = prim.get(&gltf::Semantic::Positions) else {
            return Err(at.primitive("has no POSITION attribute"));
        };
        self.load_accessor_buffers(&positions)?;
        self.check_accessor(&positions, Expect::Vec3F32).map_err(|r| at.accessor(&positions, r))?;
        let vertex_count = positions.count();
        self.count_vertices(vertex_count)?;
        let indices = prim.indices();
        if let Some(ia) = &indices {
            self.load_accessor_buffers(ia)?;
            self.check_accessor(ia, Expect::Index).map_err(|r| at.accessor(ia, r))?;
        }
        let corners = indices.as_ref().map_or(vertex_count, gltf::Accessor::count);
        self.count_triangles(triangle_count(prim.mode(), corners))?;
        let normals = self.normals_readable(prim, vertex_count);
        Ok(CheckedPrimitive { positions, indices, vertex_count, normals })
    }

    /// Adds `n` vertices to those read so far, keeping the total within `max_vertices` and each
    /// primitive's indices within `u32`.
    fn count_vertices(&mut self, n: usize) -> Result<(), SceneError> {
        let vertices = self.vertices.saturating_add(n as u64);
        if vertices > self.limits.max_vertices || n > u32::MAX as usize {
            return Err(SceneError::TooLarge {
                file: self.file.into(),
                what: "the number of vertices (every instance counted)".into(),
                actual: vertices,
                limit: self.limits.max_vertices.min(u64::from(u32::MAX)),
            });
        }
        self.vertices = vertices;
        Ok(())
    }

    /// Checks that `n` more triangles keep the scene within `max_triangles`.
    fn count_triangles(&self, n: u64) -> Result<(), SceneError> {
        let total = self.scene.stats.triangles as u64 + n;
        if total > self.limits.max_triangles {
            return Err(SceneError::TooLarge {
                file: self.file.into(),
                what: "the number of triangles".into(),
                actual: total,
                limit: self.limits.max_triangles,
            });
        }
        Ok(())
    }

    /// Whether the primitive's NORMAL can be read: one per vertex, of type VEC3 float, inside its
    /// buffer. One present but unusable is counted in `dropped_normals` (geometric normals apply).
    fn normals_readable(&mut self, prim: &gltf::Primitive, vertex_count: usize) -> bool {
        let Some(na) = prim.get(&gltf::Semantic::Normals) else {
            return false;
        };
        let usable = na.count() == vertex_count
            && self.load_accessor_buffers(&na).is_ok()
            && self.check_accessor(&na, Expect::Vec3F32).is_ok();
        if !usable {
            self.dropped_normals += 1;
        }
        usable
    }

    /// World-space positions (metres), exactly one per vertex.
    fn read_positions(
        &self,
        prim: &gltf::Primitive,
        checked: &CheckedPrimitive,
        placement: &Placement,
        at: &PrimitiveAt,
    ) -> Result<Vec<Vec3>, SceneError> {
        let reader = prim.reader(buffer_data(&self.buffers));
        let Some(it) = reader.read_positions() else {
            return Err(at.accessor(&checked.positions, "cannot be read".into()));
        };
        let positions: Vec<Vec3> = it.map(|p| placement.point(p)).collect();
        if positions.len() != checked.vertex_count {
            return Err(at.accessor(
                &checked.positions,
                format!("yielded {} of {} positions", positions.len(), checked.vertex_count),
            ));
        }
        Ok(positions)
    }

    /// World-space unit normals, one per vertex, of a NORMAL that passed [`Self::normals_readable`].
    /// `None` if the reader yields none; also `None`, counted in `dropped_normals`, if it yields the
    /// wrong number or a vector that the transform leaves non-finite or near zero.
    fn read_normals(
        &mut self,
        prim: &gltf::Primitive,
        vertex_count: usize,
        placement: &Placement,
    ) -> Option<Vec<Vec3>> {
        let reader = prim.reader(buffer_data(&self.buffers));
        let normals: Vec<Vec3> = reader.read_normals()?.map(|n| placement.normal(n)).collect();
        if normals.len() == vertex_count && normals.iter().all(|v| v.is_finite() && v.length_squared() > 0.5) {
            Some(normals)
        } else {
            self.dropped_normals += 1;
            None
        }
    }

    /// The primitive's corner list: its indices, each checked to be below the vertex count, or the
    /// vertices in order when it has none.
    fn read_corners(
        &self,
        prim: &gltf::Primitive,
        checked: &CheckedPrimitive,
        at: &PrimitiveAt,
    ) -> Result<Vec<u32>, SceneError> {
        let reader = prim.reader(buffer_data(&self.buffers));
        let vertex_count = checked.vertex_count;
        match (&checked.indices, reader.read_indices()) {
            (Some(ia), Some(it)) => {
                let v: Vec<u32> = it.into_u32().collect();
                if v.len() != ia.count() {
                    return Err(at.accessor(ia, format!("yielded {} of {} indices", v.len(), ia.count())));
                }
                if let Some(&bad) = v.iter().find(|&&i| i as usize >= vertex_count) {
                    return Err(at.accessor(
                        ia,
                        format!("holds index {bad}, but the primitive has only {vertex_count} vertices"),
                    ));
                }
                Ok(v)
            }
            (Some(ia), None) => Err(at.accessor(ia, "cannot be read".into())),
            (None, _) => Ok((0..vertex_count as u32).collect()),
        }
    }

    /// `TEXCOORD_n` for each set the material's textures sample, where it is usable (one finite
    /// pair per vertex, of a texture-coordinate type, inside its buffer). A set that is missing or
    /// unusable is `None` and a warning: the material's factor alone applies there.
    fn read_tex_coords(
        &mut self,
        prim: &gltf::Primitive,
        material: usize,
        vertex_count: usize,
        location: &str,
    ) -> [Option<Vec<glam::Vec2>>; 2] {
        let textures = self.scene.materials[material].textures;
        let mut uvs: [Option<Vec<glam::Vec2>>; 2] = [None, None];
        for set in [textures.base_color, textures.emissive].into_iter().flatten().map(|t| t.texcoord) {
            let set = set as usize;
            if uvs[set].is_some() {
                continue;
            }
            let usable = prim
                .get(&gltf::Semantic::TexCoords(set as u32))
                .filter(|a| a.count() == vertex_count)
                .is_some_and(|a| self.load_accessor_buffers(&a).is_ok() && self.check_accessor(&a, Expect::Uv).is_ok());
            let reader = prim.reader(buffer_data(&self.buffers));
            let read = usable
                .then(|| reader.read_tex_coords(set as u32))
                .flatten()
                .map(|t| t.into_f32().map(glam::Vec2::from_array).collect::<Vec<_>>())
                .filter(|v| v.len() == vertex_count && v.iter().all(|p| p.is_finite()));
            if read.is_none() {
                self.material_warnings.push(format!(
                    "{location}: its material's texture needs TEXCOORD_{set}, which is missing or unusable; the factor alone applies"
                ));
            }
            uvs[set] = read;
        }
        uvs
    }

    /// Point and spot lights become point sources, directional lights suns.
    fn light(&mut self, node: &Named, light: &gltf::khr_lights_punctual::Light, world: &DMat4) {
        let intensity = Rgb::from_f32(light.color()) * f64::from(light.intensity());
        let position = world.transform_point3(DVec3::ZERO);
        let axis = world.transform_vector3(DVec3::NEG_Z).normalize_or_zero();
        let spot = match light.kind() {
            gltf::khr_lights_punctual::Kind::Directional => {
                if !(intensity.is_finite() && intensity.min_channel() >= 0.0) || axis == DVec3::ZERO {
                    self.material_warnings
                        .push(format!("node {node}: light with non-finite or negative values skipped"));
                    return;
                }
                let irradiance = crate::color::Irradiance(intensity);
                self.scene.lights.suns.push(super::Sun { node: node.clone(), direction: axis, irradiance });
                return;
            }
            gltf::khr_lights_punctual::Kind::Point => None,
            gltf::khr_lights_punctual::Kind::Spot { inner_cone_angle, outer_cone_angle } => {
                Some(super::Spot { axis: axis.as_vec3(), inner: inner_cone_angle, outer: outer_cone_angle })
            }
        };
        let valid = intensity.is_finite()
            && intensity.min_channel() >= 0.0
            && position.is_finite()
            && spot.is_none_or(|s| s.axis != glam::Vec3::ZERO && s.outer.is_finite() && s.inner.is_finite());
        if !valid {
            self.material_warnings.push(format!("node {node}: light with non-finite or negative values skipped"));
            return;
        }
        self.scene.lights.points.push(super::PointLight {
            node: node.clone(),
            position: position.as_vec3(),
            intensity,
            spot,
        });
    }

    fn camera(&mut self, node: &Named, cam: &gltf::Camera, world: &DMat4) -> Result<(), SceneError> {
        if self.scene.cameras.len() >= self.limits.max_cameras {
            return Err(SceneError::TooLarge {
                file: self.file.into(),
                what: "the number of cameras".into(),
                actual: self.scene.cameras.len() as u64 + 1,
                limit: self.limits.max_cameras as u64,
            });
        }
        let source = Named { index: cam.index(), name: cam.name().map(str::to_owned) };
        let eye = world.transform_point3(DVec3::ZERO);
        let forward = world.transform_vector3(DVec3::NEG_Z).normalize_or_zero();
        let up_raw = world.transform_vector3(DVec3::Y);
        let up = (up_raw - forward * up_raw.dot(forward)).normalize_or_zero();
        let projection = match cam.projection() {
            gltf::camera::Projection::Perspective(p) => {
                Projection::Perspective { yfov: p.yfov(), aspect: p.aspect_ratio(), znear: p.znear() }
            }
            gltf::camera::Projection::Orthographic(o) => {
                Projection::Orthographic { xmag: o.xmag().abs(), ymag: o.ymag().abs(), znear: o.znear() }
            }
        };
        let valid = match projection {
            Projection::Perspective { yfov, aspect, znear } => {
                yfov.is_finite()
                    && yfov > 0.0
                    && yfov < std::f32::consts::PI
                    && aspect.is_none_or(|a| a.is_finite() && a > 0.0)
                    && znear.is_finite()
                    && znear > 0.0
            }
            Projection::Orthographic { xmag, ymag, znear } => {
                xmag.is_finite() && ymag.is_finite() && xmag > 0.0 && ymag > 0.0 && znear.is_finite()
            }
        };
        if !valid || forward == DVec3::ZERO || up == DVec3::ZERO || !eye.is_finite() {
            self.ignored.orthographic_yfov_bad += 1;
            return Ok(());
        }
        self.scene.cameras.push(Camera {
            source: Some(source),
            node: Some(node.clone()),
            eye: eye.as_vec3(),
            forward: forward.as_vec3(),
            up: up.as_vec3(),
            projection,
        });
        Ok(())
    }

    fn finish(mut self) -> Result<Scene, SceneError> {
        let ig = &self.ignored;
        let w = &mut self.scene.warnings;
        w.append(&mut self.material_warnings);
        if ig.skipped_points_lines > 0 {
            w.push(format!("skipped {} point or line primitive(s): radiosity needs surfaces", ig.skipped_points_lines));
        }
        if self.dropped_normals > 0 {
            w.push(format!(
                "{} primitive(s) have unusable NORMAL data (wrong type or count, or zero/non-finite vectors); geometric normals used",
                self.dropped_normals
            ));
        }
        if ig.skins > 0 || ig.animations || ig.morph_targets > 0 {
            w.push("skins, morph targets and animations are ignored: the bind pose is rendered".into());
        }
        if ig.orthographic_yfov_bad > 0 {
            w.push(format!("{} camera(s) with invalid parameters skipped", ig.orthographic_yfov_bad));
        }
        self.scene.stats =
            SceneStats { triangles: self.scene.stats.triangles, skipped_primitives: ig.skipped_points_lines };
        Ok(self.scene)
    }
}

/// How many triangles [`assemble`] makes of `corners` corners.
fn triangle_count(mode: Mode, corners: usize) -> u64 {
    let n = match mode {
        Mode::Triangles => corners / 3,
        Mode::TriangleStrip | Mode::TriangleFan => corners.saturating_sub(2),
        Mode::Points | Mode::Lines | Mode::LineLoop | Mode::LineStrip => 0,
    };
    n as u64
}

/// Turns a primitive's corner list into triangles (glTF 2.0 spec §3.7.2.1).
fn assemble(mode: Mode, c: &[u32]) -> Vec<[u32; 3]> {
    match mode {
        Mode::Triangles => c.chunks_exact(3).map(|t| [t[0], t[1], t[2]]).collect(),
        // p_i = {v_i, v_{i+(1+i%2)}, v_{i+(2−i%2)}}: every other triangle swaps to keep the winding.
        Mode::TriangleStrip => (0..c.len().saturating_sub(2))
            .map(|i| if i % 2 == 0 { [c[i], c[i + 1], c[i + 2]] } else { [c[i], c[i + 2], c[i + 1]] })
            .collect(),
        // p_i = {v_{i+1}, v_{i+2}, v_0}.
        Mode::TriangleFan => (0..c.len().saturating_sub(2)).map(|i| [c[i + 1], c[i + 2], c[0]]).collect(),
        Mode::Points | Mode::Lines | Mode::LineLoop | Mode::LineStrip => Vec::new(),
    }
}

fn buffer_label(b: &gltf::Buffer) -> String {
    Named { index: b.index(), name: b.name().map(str::to_owned) }.to_string()
}

fn accessor_label(a: &gltf::Accessor) -> String {
    Named { index: a.index(), name: a.name().map(str::to_owned) }.to_string()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn strips_and_fans_keep_winding() {
        assert_eq!(assemble(Mode::TriangleStrip, &[0, 1, 2, 3]), vec![[0, 1, 2], [1, 3, 2]]);
        assert_eq!(assemble(Mode::TriangleFan, &[0, 1, 2, 3]), vec![[1, 2, 0], [2, 3, 0]]);
        assert_eq!(assemble(Mode::Triangles, &[0, 1, 2, 3]), vec![[0, 1, 2]]);
        assert!(assemble(Mode::TriangleStrip, &[0, 1]).is_empty());
        for mode in [Mode::Triangles, Mode::TriangleStrip, Mode::TriangleFan, Mode::Points, Mode::Lines] {
            for n in 0..8 {
                let corners: Vec<u32> = (0..n).collect();
                assert_eq!(triangle_count(mode, corners.len()), assemble(mode, &corners).len() as u64, "{mode:?} {n}");
            }
        }
    }
}
