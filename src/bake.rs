//! The baked glTF: the solved mesh as it is displayed, for the real-time engines that take baked
//! diffuse light as per-vertex colour (three.js, Babylon.js, Godot, Bevy, Unity, Blender).
//!
//! One solve serves every view: the file holds the solved mesh's triangles with the vertex values
//! the camera render interpolates ([`crate::model::Model::corner_values`]), so a viewer and the EXR
//! agree. Its layout follows the input's so it opens where the input came from:
//!
//! * one node per input node (named as it was; the geometry in world space, so nodes carry no
//!   transform), one mesh per node with the input mesh's name, and in it one primitive per input
//!   material with `POSITION`, `NORMAL`, the `TEXCOORD_n` sets the input had and `COLOR_0` (float
//!   RGB, linear); materials keep their names;
//! * a double-sided surface becomes both of its sides as single-sided triangles (each side has its
//!   own solved light, which one double-sided triangle could not show);
//! * the scene's cameras and `KHR_lights_punctual` point and spot lights, on nodes named as theirs.
//!
//! Two bake modes ([`Bake`], the `bake` setting), chosen per material:
//!
//! * [`Bake::Radiance`]: `COLOR_0` is the exitant radiance `L = B/π`; the material is
//!   `KHR_materials_unlit` with a white base colour. Exact for untextured materials.
//! * [`Bake::Irradiance`] (the default for a material with a `baseColorTexture`): `COLOR_0` is the
//!   radiance divided by the element's mean reflectance ρ̄ (what a white surface would show, `H/π`
//!   for irradiance `H`); the material is unlit with its base-colour factor and texture, so the
//!   engine shows `baseColor(x) × COLOR_0` and texture detail stays as sharp as the texture.
//!
//! Range: glTF requires `COLOR_0` in 0..=1, so emitters carry their own light in the material
//! (`emissiveFactor × KHR_materials_emissive_strength`, a lit material: the unlit model ignores
//! emission) and `COLOR_0` holds only reflected light, every value divided by one factor per file,
//! the largest, so nothing clips. Every light quantity in the file is in that unit, and the asset's
//! `extras.hemirad` records it with the PNG's display transform:
//!
//! * `radiance_scale`: W·m⁻²·sr⁻¹ per unit. Radiance anywhere is
//!   `L(x) = radiance_scale × (baseColor(x) × COLOR_0(x) + emissive(x))`, with
//!   `baseColor = baseColorFactor × baseColorTexture` and
//!   `emissive = emissiveFactor × emissiveStrength × emissiveTexture` (linear); a punctual light's
//!   intensity × `radiance_scale` is W/sr.
//! * `exposure` (the linear factor the PNG applied, auto exposure resolved) and `tonemap` (its tone
//!   curve): the PNG shows `sRGB(tonemap(L × exposure))`, so a viewer that exposes by
//!   `radiance_scale × exposure` shows the file as the PNG looks.
//! * `camera`: the index of the camera the PNG is rendered from (one is added, named
//!   [`VIEW_CAMERA_NAME`], when hemirad framed the scene itself).
//!
//! Each material's `extras.hemirad.bake` names its mode.

use crate::color::{Radiosity, Rgb};
use crate::mesh::{Mesh, Side};
use crate::output::{exposure_scale, Exposure, Frame, OutputError};
use crate::scene::texture::{TextureRef, Wrap};
use crate::scene::{Camera, Material, Named, PointLight, Projection};
use glam::{DVec3, Mat3, Quat, Vec2, Vec3};
use serde_json::{json, Map, Value};
use std::collections::HashMap;

/// What the vertex colours of a material's primitive hold (see the module docs).
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum Bake {
    /// The exitant radiance; unlit white materials.
    Radiance,
    /// The radiance over the element's mean reflectance; materials keep their base colour.
    Irradiance,
}

impl Bake {
    pub fn as_str(self) -> &'static str {
        match self {
            Bake::Radiance => "radiance",
            Bake::Irradiance => "irradiance",
        }
    }

    /// The mode of `material`: the one asked for, else irradiance where it has a base-colour
    /// texture and radiance where it has none.
    pub fn of(asked: Option<Bake>, material: &Material) -> Bake {
        asked.unwrap_or(if material.textures.base_color.is_some() { Bake::Irradiance } else { Bake::Radiance })
    }
}

/// The name of the camera added for a view that hemirad framed itself.
pub const VIEW_CAMERA_NAME: &str = "hemirad view";

/// Largest GLB: its header counts bytes in a u32.
const MAX_GLB_BYTES: usize = u32::MAX as usize;

/// glTF's enums, as numbers (glTF 2.0 §5).
const FLOAT: u32 = 5126;
const UNSIGNED_INT: u32 = 5125;
const ARRAY_BUFFER: u32 = 34962;
const ELEMENT_ARRAY_BUFFER: u32 = 34963;
const LINEAR: u32 = 9729;
const LINEAR_MIPMAP_LINEAR: u32 = 9987;

/// A baked scene: the glTF JSON and its one binary buffer.
pub struct Baked {
    /// The document, buffer 0 without a `uri` (a GLB's binary chunk).
    root: Value,
    bin: Vec<u8>,
}

impl Baked {
    /// The JSON document.
    pub fn json(&self) -> &Value {
        &self.root
    }

    /// As binary glTF (`.glb`).
    pub fn glb(self) -> Result<Vec<u8>, OutputError> {
        let json = serde_json::to_vec(&self.root).map_err(|e| OutputError::Bake(e.to_string()))?;
        // Header, two chunk headers, both chunks padded to four bytes.
        let length = 12 + 8 + json.len().next_multiple_of(4) + 8 + self.bin.len().next_multiple_of(4);
        if length > MAX_GLB_BYTES {
            return Err(OutputError::Bake(format!(
                "the baked scene is {length} bytes, more than binary glTF's limit of {MAX_GLB_BYTES}"
            )));
        }
        let glb = gltf::binary::Glb {
            header: gltf::binary::Header { magic: *b"glTF", version: 2, length: length as u32 },
            json: json.into(),
            bin: Some(self.bin.into()),
        };
        glb.to_vec().map_err(|e| OutputError::Bake(e.to_string()))
    }

    /// As a `.gltf` document and the `.bin` it refers to by `bin_uri` (relative, beside it).
    pub fn gltf(mut self, bin_uri: &str) -> Result<(Vec<u8>, Vec<u8>), OutputError> {
        let uri = percent_encoding::utf8_percent_encode(bin_uri, percent_encoding::NON_ALPHANUMERIC).to_string();
        self.root["buffers"][0]["uri"] = Value::String(uri);
        let json = serde_json::to_vec_pretty(&self.root).map_err(|e| OutputError::Bake(e.to_string()))?;
        Ok((json, self.bin))
    }
}

/// The registry's encoder: the frame's solved state as binary glTF.
pub fn encode_glb(frame: &Frame<'_>) -> Result<Vec<u8>, OutputError> {
    bake(frame)?.glb()
}

/// Bakes the frame's solved state (see the module docs).
pub fn bake(frame: &Frame<'_>) -> Result<Baked, OutputError> {
    let prepared = frame.state.prepared;
    let model = frame.state.model;
    let mesh = &model.mesh;
    let asked = prepared.settings.bake;
    let modes: Vec<Bake> = mesh.materials.iter().map(|m| Bake::of(asked, m)).collect();

    // What each element's vertex colours reconstruct: its reflected light (display radiosity less
    // emission), over its reflectance in irradiance mode. Groups never span surfaces, so one
    // reconstruction serves both modes.
    let values: Vec<Radiosity> = mesh
        .elements
        .iter()
        .zip(frame.display)
        .map(|(e, b)| {
            let reflected = (b.0 - e.emission.0).map(|c| if c.is_finite() { c.max(0.0) } else { 0.0 });
            Radiosity(match modes[mesh.surfaces[e.surface as usize].material] {
                Bake::Radiance => reflected,
                Bake::Irradiance => reflected.zip(e.reflectance, |c, rho| if rho > 0.0 { c / rho } else { 0.0 }),
            })
        })
        .collect();
    let radiance: Vec<Rgb> = model.corner_values(&values).iter().map(|b| b.to_radiance().0).collect();
    let peak = radiance.iter().map(|c| c.max_channel()).fold(0.0, f64::max);
    let scale = if peak > 0.0 && peak.is_finite() { peak } else { 1.0 };

    let mut out = Writer::new(mesh, scale);
    let layout = Layout::of(mesh);
    let mut primitives: Vec<Vec<Value>> = vec![Vec::new(); layout.meshes.len()];
    for (p, prim) in layout.prims.iter().enumerate() {
        let material = out.material(prim.material, modes[prim.material])?;
        let elements = &layout.elements[layout.start[p]..layout.start[p + 1]];
        primitives[prim.mesh].push(out.primitive(prim, elements, &radiance, material));
    }
    let mut nodes = Vec::new();
    let mut meshes = Vec::new();
    for (m, primitives) in layout.meshes.iter().zip(primitives) {
        let mut node = json!({ "mesh": meshes.len() });
        let mut gmesh = json!({ "primitives": primitives });
        put_name(&mut node, m.node.as_ref());
        put_name(&mut gmesh, m.mesh.as_ref());
        meshes.push(gmesh);
        nodes.push(node);
    }

    let mut cameras = Vec::new();
    let mut view = None;
    for c in &prepared.scene_cameras {
        if view.is_none() && *c == prepared.camera {
            view = Some(cameras.len());
        }
        let (camera, node) = camera(c, mesh, cameras.len());
        cameras.push(camera);
        nodes.push(node);
    }
    let view = match view {
        Some(v) => v,
        None => {
            let (mut camera, mut node) = camera(&prepared.camera, mesh, cameras.len());
            camera["name"] = json!(VIEW_CAMERA_NAME);
            node["name"] = json!(VIEW_CAMERA_NAME);
            cameras.push(camera);
            nodes.push(node);
            cameras.len() - 1
        }
    };
    let mut lights = Vec::new();
    for l in &model.lights.points {
        let (light, node) = light(l, scale, lights.len());
        lights.push(light);
        nodes.push(node);
    }

    let display = frame.view.display;
    let exposure = match display.exposure {
        Exposure::Ev(ev) => 2f64.powf(ev),
        Exposure::Auto => exposure_scale(frame.picture(), Exposure::Auto),
    };
    let mut used = out.extensions_used.clone();
    if !lights.is_empty() {
        used.push("KHR_lights_punctual");
    }
    used.sort_unstable();
    used.dedup();
    let mut root = json!({
        "asset": {
            "version": "2.0",
            "generator": concat!("hemirad ", env!("CARGO_PKG_VERSION")),
            "extras": { "hemirad": {
                "radiance_scale": scale,
                "exposure": exposure,
                "tonemap": display.tonemap.as_str(),
                "camera": view,
            }},
        },
        "scene": 0,
        "scenes": [{ "nodes": (0..nodes.len()).collect::<Vec<_>>() }],
        "nodes": nodes,
        "meshes": meshes,
        "materials": out.materials,
        "accessors": out.accessors,
        "bufferViews": out.views,
        "buffers": [{ "byteLength": out.bin.len() }],
        "cameras": cameras,
    });
    let object = root.as_object_mut().ok_or_else(|| OutputError::Bake("the document is not an object".into()))?;
    for (key, list) in [("images", out.images), ("samplers", out.samplers), ("textures", out.textures)] {
        if !list.is_empty() {
            object.insert(key.into(), Value::Array(list));
        }
    }
    if !lights.is_empty() {
        object.insert("extensions".into(), json!({ "KHR_lights_punctual": { "lights": lights } }));
    }
    if !used.is_empty() {
        object.insert("extensionsUsed".into(), json!(used));
    }
    Ok(Baked { root, bin: out.bin })
}

fn put_name(object: &mut Value, named: Option<&Named>) {
    if let Some(name) = named.and_then(|n| n.name.as_ref()) {
        object["name"] = json!(name);
    }
}

/// Where each surface goes: one output mesh per input (node, mesh), one primitive per material in
/// it, and the elements of each primitive in element order.
struct Layout {
    meshes: Vec<OutMesh>,
    prims: Vec<Prim>,
    /// Elements grouped by primitive: primitive `p`'s are `elements[start[p]..start[p + 1]]`.
    elements: Vec<u32>,
    start: Vec<usize>,
}

struct OutMesh {
    node: Option<Named>,
    mesh: Option<Named>,
}

struct Prim {
    mesh: usize,
    material: usize,
    /// The texture coordinate sets any of its surfaces has.
    uv: [bool; 2],
}

impl Layout {
    fn of(mesh: &Mesh) -> Layout {
        let mut meshes: Vec<OutMesh> = Vec::new();
        let mut mesh_of: HashMap<(Option<usize>, Option<usize>), usize> = HashMap::new();
        let mut prims: Vec<Prim> = Vec::new();
        let mut prim_of: HashMap<(usize, usize), usize> = HashMap::new();
        let mut prim_of_surface = Vec::with_capacity(mesh.surfaces.len());
        for s in &mesh.surfaces {
            let key = (s.source.node.as_ref().map(|n| n.index), s.source.mesh.as_ref().map(|n| n.index));
            let m = *mesh_of.entry(key).or_insert_with(|| {
                meshes.push(OutMesh { node: s.source.node.clone(), mesh: s.source.mesh.clone() });
                meshes.len() - 1
            });
            let p = *prim_of.entry((m, s.material)).or_insert_with(|| {
                prims.push(Prim { mesh: m, material: s.material, uv: [false; 2] });
                prims.len() - 1
            });
            for k in 0..2 {
                prims[p].uv[k] |= s.has_uv[k];
            }
            prim_of_surface.push(p);
        }
        // Counting sort of the elements by primitive.
        let mut start = vec![0usize; prims.len() + 1];
        for e in &mesh.elements {
            start[prim_of_surface[e.surface as usize] + 1] += 1;
        }
        for p in 0..prims.len() {
            start[p + 1] += start[p];
        }
        let mut fill = start.clone();
        let mut elements = vec![0u32; mesh.elements.len()];
        for (i, e) in mesh.elements.iter().enumerate() {
            let p = prim_of_surface[e.surface as usize];
            elements[fill[p]] = i as u32;
            fill[p] += 1;
        }
        Layout { meshes, prims, elements, start }
    }
}

/// The document's lists and binary buffer, filled primitive by primitive.
struct Writer<'m> {
    mesh: &'m Mesh,
    /// Radiance per unit of the file's light values, W·m⁻²·sr⁻¹.
    scale: f64,
    bin: Vec<u8>,
    views: Vec<Value>,
    accessors: Vec<Value>,
    materials: Vec<Value>,
    images: Vec<Value>,
    samplers: Vec<Value>,
    textures: Vec<Value>,
    extensions_used: Vec<&'static str>,
    /// Per input material: its output material and the texture coordinate sets that one reads.
    material_of: HashMap<usize, (usize, [bool; 2])>,
    image_of: HashMap<usize, usize>,
    sampler_of: HashMap<[u32; 2], usize>,
    texture_of: HashMap<(usize, [u32; 2]), usize>,
    /// Per smoothing group: its vertex in the primitive being written (groups never span
    /// primitives), `u32::MAX` for none.
    vertex_of_group: Vec<u32>,
}

/// One vertex of a primitive: the element corner it was first made from.
#[derive(Clone, Copy)]
struct Corner {
    element: u32,
    k: u8,
}

impl<'m> Writer<'m> {
    fn new(mesh: &'m Mesh, scale: f64) -> Self {
        Writer {
            mesh,
            scale,
            bin: Vec::new(),
            views: Vec::new(),
            accessors: Vec::new(),
            materials: Vec::new(),
            images: Vec::new(),
            samplers: Vec::new(),
            textures: Vec::new(),
            extensions_used: Vec::new(),
            material_of: HashMap::new(),
            image_of: HashMap::new(),
            sampler_of: HashMap::new(),
            texture_of: HashMap::new(),
            vertex_of_group: vec![u32::MAX; mesh.group_count],
        }
    }

    /// Appends one buffer view of what `write` puts in the buffer (4-byte aligned).
    fn view(&mut self, target: Option<u32>, write: impl FnOnce(&mut Vec<u8>)) -> usize {
        self.bin.resize(self.bin.len().next_multiple_of(4), 0);
        let offset = self.bin.len();
        write(&mut self.bin);
        let mut view = json!({ "buffer": 0, "byteOffset": offset, "byteLength": self.bin.len() - offset });
        if let Some(t) = target {
            view["target"] = json!(t);
        }
        self.views.push(view);
        self.views.len() - 1
    }

    /// A tightly packed accessor on a view of its own.
    fn accessor(&mut self, kind: &str, component: u32, count: usize, write: impl FnOnce(&mut Vec<u8>)) -> usize {
        let target = if kind == "SCALAR" { ELEMENT_ARRAY_BUFFER } else { ARRAY_BUFFER };
        let view = self.view(Some(target), write);
        self.accessors.push(json!({ "bufferView": view, "componentType": component, "count": count, "type": kind }));
        self.accessors.len() - 1
    }

    fn uses(&mut self, extension: &'static str) {
        if !self.extensions_used.contains(&extension) {
            self.extensions_used.push(extension);
        }
    }

    /// The output material of input material `index` in `mode` (made at its first use), and the
    /// texture coordinate sets it reads.
    fn material(&mut self, index: usize, mode: Bake) -> Result<(usize, [bool; 2]), OutputError> {
        if let Some(&m) = self.material_of.get(&index) {
            return Ok(m);
        }
        let m = &self.mesh.materials[index];
        let mut sets = [false; 2];
        let mut pbr = json!({ "metallicFactor": 0.0, "roughnessFactor": 1.0 });
        if mode == Bake::Irradiance {
            let rho = m.reflectance.to_f32();
            pbr["baseColorFactor"] = json!([rho[0], rho[1], rho[2], 1.0]);
            if let Some(r) = m.textures.base_color {
                if let Some(info) = self.texture_info(&r)? {
                    pbr["baseColorTexture"] = info;
                    sets[r.texcoord as usize] = true;
                }
            }
        }
        let mut out = json!({ "pbrMetallicRoughness": pbr, "extras": { "hemirad": { "bake": mode.as_str() } } });
        put_name(&mut out, m.source.as_ref());
        if m.is_emitter() {
            // Lit: the unlit model ignores emission.
            let e = m.emission.0 / self.scale;
            let peak = e.max_channel();
            if peak > 1.0 {
                out["emissiveFactor"] = json!((e / peak).to_f32());
                out["extensions"] = json!({ "KHR_materials_emissive_strength": { "emissiveStrength": peak as f32 } });
                self.uses("KHR_materials_emissive_strength");
            } else {
                out["emissiveFactor"] = json!(e.to_f32());
            }
            if let Some(r) = m.textures.emissive {
                if let Some(info) = self.texture_info(&r)? {
                    out["emissiveTexture"] = info;
                    sets[r.texcoord as usize] = true;
                }
            }
        } else {
            out["extensions"] = json!({ "KHR_materials_unlit": {} });
            self.uses("KHR_materials_unlit");
        }
        self.materials.push(out);
        let made = (self.materials.len() - 1, sets);
        self.material_of.insert(index, made);
        Ok(made)
    }

    /// A material's reference to a scene texture (`None` if the scene has no such texture): its
    /// image, a sampler with its wrap modes, its coordinate set and its `KHR_texture_transform`.
    fn texture_info(&mut self, r: &TextureRef) -> Result<Option<Value>, OutputError> {
        let Some(image) = self.image(r.texture)? else { return Ok(None) };
        let wrap = r.wrap.map(|w| match w {
            Wrap::Repeat => 10497,
            Wrap::Clamp => 33071,
            Wrap::Mirror => 33648,
        });
        let samplers = &mut self.samplers;
        let sampler = *self.sampler_of.entry(wrap).or_insert_with(|| {
            samplers.push(json!({
                "magFilter": LINEAR, "minFilter": LINEAR_MIPMAP_LINEAR, "wrapS": wrap[0], "wrapT": wrap[1],
            }));
            samplers.len() - 1
        });
        let textures = &mut self.textures;
        let texture = *self.texture_of.entry((image, wrap)).or_insert_with(|| {
            textures.push(json!({ "sampler": sampler, "source": image }));
            textures.len() - 1
        });
        let mut info = json!({ "index": texture });
        if r.texcoord != 0 {
            info["texCoord"] = json!(r.texcoord);
        }
        if r.transform != TextureRef::IDENTITY {
            let (offset, rotation, scale) = transform_parts(&r.transform);
            info["extensions"] =
                json!({ "KHR_texture_transform": { "offset": offset, "rotation": rotation, "scale": scale } });
            self.uses("KHR_texture_transform");
        }
        Ok(Some(info))
    }

    /// The image of scene texture `index`: the bytes it was decoded from, or a PNG of its texels
    /// when it has none (`None` if there is no such texture).
    fn image(&mut self, index: usize) -> Result<Option<usize>, OutputError> {
        if let Some(&i) = self.image_of.get(&index) {
            return Ok(Some(i));
        }
        let Some(t) = self.mesh.textures().get(index) else { return Ok(None) };
        let mime = |b: &[u8]| match image::guess_format(b) {
            Ok(image::ImageFormat::Png) => Some("image/png"),
            Ok(image::ImageFormat::Jpeg) => Some("image/jpeg"),
            _ => None,
        };
        let view = match t.encoded.as_deref().and_then(|b| mime(b).map(|m| (b, m))) {
            Some((bytes, m)) => (self.view(None, |bin| bin.extend_from_slice(bytes)), m),
            None => {
                use image::ImageEncoder;
                let flat: Vec<u8> = t.texels.iter().flatten().copied().collect();
                let mut png = Vec::new();
                image::codecs::png::PngEncoder::new(&mut png)
                    .write_image(&flat, t.width, t.height, image::ExtendedColorType::Rgba8)
                    .map_err(|e| OutputError::Bake(format!("a texture cannot be encoded: {e}")))?;
                (self.view(None, |bin| bin.extend_from_slice(&png)), "image/png")
            }
        };
        self.images.push(json!({ "bufferView": view.0, "mimeType": view.1 }));
        self.image_of.insert(index, self.images.len() - 1);
        Ok(Some(self.images.len() - 1))
    }

    /// Writes one primitive's vertices and indices: a vertex per smoothing group (and texture
    /// coordinates, where a seam splits a group), each element's corners wound so that its
    /// radiating side is the triangle's front.
    fn primitive(&mut self, prim: &Prim, elements: &[u32], radiance: &[Rgb], material: (usize, [bool; 2])) -> Value {
        let mesh = self.mesh;
        let tris = mesh.refinement();
        let sets: Vec<usize> = (0..2).filter(|&k| prim.uv[k] || material.1[k]).collect();
        let uv_key = |c: Corner| -> [u32; 4] {
            let t = &tris[mesh.elements[c.element as usize].face as usize];
            let mut key = [0u32; 4];
            for &s in &sets {
                let uv = t.uv[s][c.k as usize];
                key[2 * s] = uv.x.to_bits();
                key[2 * s + 1] = uv.y.to_bits();
            }
            key
        };
        let mut corners: Vec<Corner> = Vec::new();
        let mut normals: Vec<DVec3> = Vec::new();
        let mut indices: Vec<u32> = Vec::with_capacity(3 * elements.len());
        let mut seams: HashMap<(u32, [u32; 4]), u32> = HashMap::new();
        for &e in elements {
            let el = &mesh.elements[e as usize];
            let (order, sign) = if el.side == Side::Back { ([0u8, 2, 1], -1.0) } else { ([0u8, 1, 2], 1.0) };
            let authored = tris[el.face as usize].n;
            for k in order {
                let g = mesh.corner_group[3 * e as usize + k as usize];
                let c = Corner { element: e, k };
                let slot = self.vertex_of_group[g as usize];
                let v = if slot == u32::MAX {
                    self.vertex_of_group[g as usize] = corners.len() as u32;
                    corners.push(c);
                    normals.push(DVec3::ZERO);
                    corners.len() as u32 - 1
                } else if sets.is_empty() || uv_key(corners[slot as usize]) == uv_key(c) {
                    slot
                } else {
                    *seams.entry((g, uv_key(c))).or_insert_with(|| {
                        corners.push(c);
                        normals.push(DVec3::ZERO);
                        corners.len() as u32 - 1
                    })
                };
                // The file's normal where it gave one, else the area-weighted mean of the faces'.
                let n = authored[k as usize].as_dvec3() * sign;
                normals[v as usize] += if n == DVec3::ZERO { el.normal * el.area } else { n };
                indices.push(v);
            }
        }
        for c in &corners {
            let g = mesh.corner_group[3 * c.element as usize + c.k as usize];
            self.vertex_of_group[g as usize] = u32::MAX;
        }

        let count = corners.len();
        let corner_at = |c: &Corner| {
            let el = &mesh.elements[c.element as usize];
            (el, mesh.faces[el.face as usize].v[c.k as usize], mesh.corner_group[3 * c.element as usize + c.k as usize])
        };
        let positions: Vec<[f32; 3]> =
            corners.iter().map(|c| mesh.positions[corner_at(c).1 as usize].as_vec3().to_array()).collect();
        let (mut lo, mut hi) = ([f32::INFINITY; 3], [f32::NEG_INFINITY; 3]);
        for p in &positions {
            for i in 0..3 {
                lo[i] = lo[i].min(p[i]);
                hi[i] = hi[i].max(p[i]);
            }
        }
        let position = self.accessor("VEC3", FLOAT, count, |bin| positions.iter().flatten().for_each(|x| put(bin, *x)));
        self.accessors[position]["min"] = json!(lo);
        self.accessors[position]["max"] = json!(hi);
        drop(positions);
        let normal = self.accessor("VEC3", FLOAT, count, |bin| {
            for (c, n) in corners.iter().zip(&normals) {
                let n = n.try_normalize().unwrap_or(corner_at(c).0.normal).as_vec3();
                n.to_array().iter().for_each(|x| put(bin, *x));
            }
        });
        let mut attributes = Map::new();
        attributes.insert("POSITION".into(), json!(position));
        attributes.insert("NORMAL".into(), json!(normal));
        for &s in &sets {
            let uv = self.accessor("VEC2", FLOAT, count, |bin| {
                for c in &corners {
                    let t = &tris[mesh.elements[c.element as usize].face as usize];
                    let uv: Vec2 = t.uv[s][c.k as usize];
                    put(bin, uv.x);
                    put(bin, uv.y);
                }
            });
            attributes.insert(format!("TEXCOORD_{s}"), json!(uv));
        }
        let scale = self.scale;
        let color = self.accessor("VEC3", FLOAT, count, |bin| {
            for c in &corners {
                let v = radiance[corner_at(c).2 as usize] / scale;
                v.to_f32().iter().for_each(|x| put(bin, if x.is_finite() { x.clamp(0.0, 1.0) } else { 0.0 }));
            }
        });
        attributes.insert("COLOR_0".into(), json!(color));
        let index = self.accessor("SCALAR", UNSIGNED_INT, indices.len(), |bin| {
            indices.iter().for_each(|&i| bin.extend_from_slice(&i.to_le_bytes()))
        });
        json!({ "attributes": attributes, "indices": index, "material": material.0 })
    }
}

fn put(bin: &mut Vec<u8>, x: f32) {
    bin.extend_from_slice(&x.to_le_bytes());
}

/// `KHR_texture_transform`'s offset, rotation (radians) and scale of a transform matrix
/// ([`TextureRef::transform_from`] inverted: the matrix is `T · R · S`, `R = [c s; −s c]`).
fn transform_parts(m: &[[f32; 3]; 2]) -> ([f32; 2], f32, [f32; 2]) {
    let sx = m[0][0].hypot(m[1][0]);
    let rotation = if sx > 0.0 { (-m[1][0]).atan2(m[0][0]) } else { 0.0 };
    let (s, c) = rotation.sin_cos();
    // Columns: (c·sx, −s·sx) and (s·sy, c·sy).
    let sy = s * m[0][1] + c * m[1][1];
    ([m[0][2], m[1][2]], rotation, [sx, sy])
}

/// A camera and the node that places it: at the eye, looking down its −z axis with +y up (glTF
/// 2.0 §3.10). An orthographic camera needs a far plane, which the scene does not keep: one
/// beyond every point of the mesh.
fn camera(c: &Camera, mesh: &Mesh, index: usize) -> (Value, Value) {
    let forward = c.forward.normalize_or(Vec3::NEG_Z);
    let right = forward.cross(c.up).try_normalize().unwrap_or_else(|| forward.any_orthonormal_vector());
    let up = right.cross(forward);
    let rotation = Quat::from_mat3(&Mat3::from_cols(right, up, -forward)).normalize();
    let mut camera = match c.projection {
        Projection::Perspective { yfov, aspect, znear } => {
            let mut p = json!({ "yfov": yfov, "znear": znear });
            if let Some(a) = aspect {
                p["aspectRatio"] = json!(a);
            }
            json!({ "type": "perspective", "perspective": p })
        }
        Projection::Orthographic { xmag, ymag, znear } => {
            let znear = znear.max(0.0);
            let reach = mesh.positions.first().map_or(0.0, |p| p.distance(c.eye.as_dvec3())) + mesh.extent;
            let zfar = (f64::from(znear) + reach).max(f64::from(znear) * 2.0 + 1e-3);
            json!({ "type": "orthographic", "orthographic": { "xmag": xmag, "ymag": ymag, "znear": znear, "zfar": zfar } })
        }
    };
    put_name(&mut camera, c.source.as_ref());
    let mut node = json!({ "camera": index, "translation": c.eye.to_array(), "rotation": rotation.to_array() });
    put_name(&mut node, c.node.as_ref());
    (camera, node)
}

/// A `KHR_lights_punctual` light (intensity in the file's unit, `scale` W/sr) and its node, which
/// points a spot's cone down its −z axis.
fn light(l: &PointLight, scale: f64, index: usize) -> (Value, Value) {
    let i = l.intensity / scale;
    let peak = i.max_channel();
    let color = if peak > 0.0 { i / peak } else { Rgb::ONE };
    let mut light = json!({ "type": "point", "color": color.to_f32(), "intensity": peak as f32 });
    let mut node = json!({
        "translation": l.position.to_array(),
        "extensions": { "KHR_lights_punctual": { "light": index } },
    });
    if let Some(s) = l.spot {
        // glTF wants 0 ≤ inner < outer ≤ π/2; a hard-edged cone has its inner angle just inside.
        let outer = s.outer.clamp(1e-6, std::f32::consts::FRAC_PI_2);
        let inner = s.inner.clamp(0.0, outer * 0.999);
        light["type"] = json!("spot");
        light["spot"] = json!({ "innerConeAngle": inner, "outerConeAngle": outer });
        let rotation = Quat::from_rotation_arc(Vec3::NEG_Z, s.axis.normalize_or(Vec3::NEG_Z));
        node["rotation"] = json!(rotation.normalize().to_array());
    }
    put_name(&mut light, Some(&l.node));
    put_name(&mut node, Some(&l.node));
    (light, node)
}
