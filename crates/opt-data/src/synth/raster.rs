//! A software rasteriser: z-buffered triangles with perspective-correct interpolation.
//!
//! Sampling convention (docs/conventions.md): pixel `(u, v)` samples the ray through the integer
//! image coordinate `(u, v)`, `((u − cx)/fx, (v − cy)/fy, 1)` — the same convention as the
//! back-projection `x = (u − cx) z / fx`. So the depth and NOCS written for a pixel belong to the
//! same surface point: back-projecting the depth gives `s R C + t` of the interpolated NOCS `C`
//! up to float rounding, which is what makes the rendered ground truth exact.

use nalgebra::Vector3;
use opt_geometry::{ImageSize, Intrinsics, Sim3};

use super::families::ObjectModel;

/// Nearest depth a triangle vertex may have (m); triangles crossing it are not drawn.
pub const NEAR_PLANE: f64 = 0.01;

/// "No object" in the instance buffer (NOCS's background value).
pub const BACKGROUND: u8 = 255;

/// One object to draw.
#[derive(Debug, Clone, Copy)]
pub struct RenderObject<'a> {
    /// The instance's model (NOCS-frame mesh and materials).
    pub model: &'a ObjectModel,
    /// NOCS → camera: `X = s R C + t`.
    pub pose: Sim3,
    /// Value written to the instance buffer (1..=254).
    pub instance_id: u8,
}

/// A directional light in the camera frame.
#[derive(Debug, Clone, Copy)]
pub struct Light {
    /// Unit vector from the surface towards the light.
    pub direction: Vector3<f64>,
    /// Ambient term.
    pub ambient: f32,
    /// Diffuse (Lambert) term.
    pub diffuse: f32,
}

/// A textured plane (the table) in the camera frame: points `X` with `normal · X = offset`.
#[derive(Debug, Clone, Copy)]
pub struct TablePlane {
    /// Unit normal, pointing towards the camera side.
    pub normal: Vector3<f64>,
    /// Plane offset (m).
    pub offset: f64,
    /// Two in-plane unit axes and an origin for the checker texture.
    pub axes: [Vector3<f64>; 2],
    /// Texture origin.
    pub origin: Vector3<f64>,
    /// Checker cell (m).
    pub cell: f64,
    /// The two checker colours.
    pub colours: [[f32; 3]; 2],
    /// Farthest depth the sensor sees the table at (m).
    pub max_depth: f64,
}

/// What is behind everything: a pixel-space pattern with no depth.
#[derive(Debug, Clone, Copy)]
pub struct Backdrop {
    /// Stripe width in pixels.
    pub stripe: usize,
    /// The two colours.
    pub colours: [[f32; 3]; 2],
}

/// Every buffer of one rendered view, row-major `height × width`.
#[derive(Debug, Clone, PartialEq)]
pub struct RenderOutput {
    /// Image size.
    pub size: ImageSize,
    /// Shaded colour, linear [0, 1].
    pub rgb: Vec<[f32; 3]>,
    /// Depth along the optical axis (m); 0 where nothing with depth is seen.
    pub depth: Vec<f32>,
    /// Instance id of the visible object, [`BACKGROUND`] elsewhere (table included).
    pub instance: Vec<u8>,
    /// NOCS coordinates of the visible object point (zeros off objects).
    pub nocs: Vec<[f32; 3]>,
    /// Part index of the visible object triangle (0 off objects).
    pub part: Vec<u8>,
    /// |cos| of the angle between the surface normal and the viewing ray (1 off surfaces).
    pub view_cosine: Vec<f32>,
    /// Pixels each object covers when nothing else occludes it (its silhouette), per input
    /// object.
    pub silhouette_pixels: Vec<usize>,
}

fn edge(a: (f64, f64), b: (f64, f64), p: (f64, f64)) -> f64 {
    (b.0 - a.0) * (p.1 - a.1) - (b.1 - a.1) * (p.0 - a.0)
}

/// Renders objects over an optional table and a backdrop.
pub fn render(
    objects: &[RenderObject<'_>],
    intrinsics: &Intrinsics,
    size: ImageSize,
    light: &Light,
    table: Option<&TablePlane>,
    backdrop: &Backdrop,
) -> RenderOutput {
    let mut canvas = Canvas::new(intrinsics, size);
    // Table and backdrop first: objects are z-tested against the table.
    canvas.draw_background(table, backdrop, light);
    let mut covered = vec![false; size.pixels()];
    let silhouette_pixels = objects
        .iter()
        .enumerate()
        .map(|(index, object)| {
            covered.iter_mut().for_each(|c| *c = false);
            canvas.draw_object(index, object, &mut covered)
        })
        .collect();
    canvas.shade_objects(objects, light, silhouette_pixels)
}

/// The buffers of one view while it is drawn, row-major `height × width`.
struct Canvas<'a> {
    intrinsics: &'a Intrinsics,
    size: ImageSize,
    /// Depth of the nearest surface drawn so far (m).
    zbuf: Vec<f64>,
    /// Index of the object seen at the pixel, `usize::MAX` for none.
    owner: Vec<usize>,
    nocs: Vec<[f32; 3]>,
    part: Vec<u8>,
    /// Unit face normal of the object surface seen, facing the camera.
    normal: Vec<Vector3<f64>>,
    view_cosine: Vec<f32>,
    rgb: Vec<[f32; 3]>,
    depth: Vec<f32>,
}

/// One triangle of an object as [`Canvas::draw_triangle`] draws it: its corners in the camera
/// frame and in the object's canonical (NOCS) frame, and its part index.
struct Triangle {
    camera: [Vector3<f64>; 3],
    canonical: [Vector3<f64>; 3],
    part: u8,
}

impl<'a> Canvas<'a> {
    fn new(intrinsics: &'a Intrinsics, size: ImageSize) -> Self {
        let n = size.pixels();
        Canvas {
            intrinsics,
            size,
            zbuf: vec![f64::INFINITY; n],
            owner: vec![usize::MAX; n],
            nocs: vec![[0.0f32; 3]; n],
            part: vec![0u8; n],
            normal: vec![Vector3::<f64>::zeros(); n],
            view_cosine: vec![1.0f32; n],
            rgb: vec![[0.0f32; 3]; n],
            depth: vec![0.0f32; n],
        }
    }

    /// The viewing ray through pixel `(u, v)`, scaled to depth 1.
    fn ray(&self, u: usize, v: usize) -> Vector3<f64> {
        let k = self.intrinsics;
        Vector3::new((u as f64 - k.cx) / k.fx, (v as f64 - k.cy) / k.fy, 1.0)
    }

    fn project(&self, p: &Vector3<f64>) -> (f64, f64) {
        let k = self.intrinsics;
        (k.fx * p.x / p.z + k.cx, k.fy * p.y / p.z + k.cy)
    }

    /// The table (shaded, z-buffered) where its plane is in range, the backdrop elsewhere.
    fn draw_background(&mut self, table: Option<&TablePlane>, backdrop: &Backdrop, light: &Light) {
        let w = self.size.width;
        for v in 0..self.size.height {
            for u in 0..w {
                let i = v * w + u;
                let d = self.ray(u, v);
                if let Some(t) = table {
                    let denom = t.normal.dot(&d);
                    if denom.abs() > 1e-12 {
                        let z = t.offset / denom; // d.z = 1, so the ray parameter is the depth
                        if z > NEAR_PLANE && z <= t.max_depth {
                            self.zbuf[i] = z;
                            self.depth[i] = z as f32;
                            let x = d * z;
                            let rel = x - t.origin;
                            let k = ((rel.dot(&t.axes[0]) / t.cell).floor()
                                + (rel.dot(&t.axes[1]) / t.cell).floor())
                                as i64;
                            let albedo = t.colours[k.rem_euclid(2) as usize];
                            let shade = light.ambient
                                + light.diffuse * t.normal.dot(&light.direction).max(0.0) as f32;
                            self.rgb[i] = albedo.map(|c| c * shade);
                            self.view_cosine[i] = (denom.abs() / d.norm()) as f32;
                            continue;
                        }
                    }
                }
                self.rgb[i] = backdrop.colours[((u + v) / backdrop.stripe.max(1)) % 2];
            }
        }
    }

    /// Rasterises object `index` z-tested against what is drawn; returns how many pixels its
    /// silhouette covers (`covered`, cleared by the caller, marks them).
    fn draw_object(
        &mut self,
        index: usize,
        object: &RenderObject<'_>,
        covered: &mut [bool],
    ) -> usize {
        let mesh = &object.model.mesh;
        let cam: Vec<Vector3<f64>> = mesh
            .positions
            .iter()
            .map(|c| object.pose.apply(c))
            .collect();
        let mut silhouette = 0;
        for (t, tri) in mesh.triangles.iter().enumerate() {
            let corners = tri.map(|k| k as usize);
            let triangle = Triangle {
                camera: corners.map(|k| cam[k]),
                canonical: corners.map(|k| mesh.positions[k]),
                part: mesh.parts[t],
            };
            silhouette += self.draw_triangle(index, &triangle, covered);
        }
        silhouette
    }

    /// Draws one triangle of object `index`; returns how many pixels it newly marks in `covered`.
    fn draw_triangle(&mut self, index: usize, triangle: &Triangle, covered: &mut [bool]) -> usize {
        let [pa, pb, pc] = triangle.camera;
        if pa.z < NEAR_PLANE || pb.z < NEAR_PLANE || pc.z < NEAR_PLANE {
            return 0;
        }
        let (sa, sb, sc) = (self.project(&pa), self.project(&pb), self.project(&pc));
        let area = edge(sa, sb, sc);
        if area.abs() < 1e-12 {
            return 0;
        }
        let (w, h) = (self.size.width, self.size.height);
        let u0 = sa.0.min(sb.0).min(sc.0).ceil().max(0.0);
        let u1 = sa.0.max(sb.0).max(sc.0).floor().min(w as f64 - 1.0);
        let v0 = sa.1.min(sb.1).min(sc.1).ceil().max(0.0);
        let v1 = sa.1.max(sb.1).max(sc.1).floor().min(h as f64 - 1.0);
        if u0 > u1 || v0 > v1 {
            return 0;
        }
        let mut face = (pb - pa).cross(&(pc - pa));
        let face_norm = face.norm();
        if face_norm == 0.0 {
            return 0;
        }
        face /= face_norm;
        if face.dot(&pa) > 0.0 {
            face = -face;
        }
        let [ca, cb, cc] = triangle.canonical;
        let inv_area = 1.0 / area;
        let mut newly_covered = 0;
        for v in v0 as usize..=v1 as usize {
            for u in u0 as usize..=u1 as usize {
                let p = (u as f64, v as f64);
                let l0 = edge(sb, sc, p) * inv_area;
                let l1 = edge(sc, sa, p) * inv_area;
                let l2 = edge(sa, sb, p) * inv_area;
                // Inclusive edges (with a hair of slack) leave no cracks between triangles.
                if l0 < -1e-9 || l1 < -1e-9 || l2 < -1e-9 {
                    continue;
                }
                let (q0, q1, q2) = (l0 / pa.z, l1 / pb.z, l2 / pc.z);
                let z = 1.0 / (q0 + q1 + q2);
                let i = v * w + u;
                if !covered[i] {
                    covered[i] = true;
                    newly_covered += 1;
                }
                if z >= self.zbuf[i] {
                    continue;
                }
                self.zbuf[i] = z;
                let coord = (ca * q0 + cb * q1 + cc * q2) * z;
                self.owner[i] = index;
                self.nocs[i] = [coord.x as f32, coord.y as f32, coord.z as f32];
                self.part[i] = triangle.part;
                self.normal[i] = face;
            }
        }
        newly_covered
    }

    /// Shades the pixels the objects own and assembles the view's buffers.
    fn shade_objects(
        mut self,
        objects: &[RenderObject<'_>],
        light: &Light,
        silhouette_pixels: Vec<usize>,
    ) -> RenderOutput {
        let w = self.size.width;
        let mut instance = vec![BACKGROUND; self.size.pixels()];
        for v in 0..self.size.height {
            for u in 0..w {
                let i = v * w + u;
                let Some(object) = objects.get(self.owner[i]) else {
                    self.nocs[i] = [0.0; 3];
                    continue;
                };
                instance[i] = object.instance_id;
                self.depth[i] = self.zbuf[i] as f32;
                let nocs = self.nocs[i];
                let c = Vector3::new(nocs[0] as f64, nocs[1] as f64, nocs[2] as f64);
                let albedo = object.model.materials[self.part[i] as usize].albedo_at(&c);
                let normal = self.normal[i];
                let shade =
                    light.ambient + light.diffuse * normal.dot(&light.direction).max(0.0) as f32;
                self.rgb[i] = albedo.map(|a| a * shade);
                let d = self.ray(u, v);
                self.view_cosine[i] = (normal.dot(&d).abs() / d.norm()) as f32;
            }
        }
        RenderOutput {
            size: self.size,
            rgb: self.rgb,
            depth: self.depth,
            instance,
            nocs: self.nocs,
            part: self.part,
            view_cosine: self.view_cosine,
            silhouette_pixels,
        }
    }
}
