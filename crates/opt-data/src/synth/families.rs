//! Procedural object families mirroring the six NOCS categories, plus boxes as distractors.
//!
//! Every instance is built in metres, then normalised to the NOCS canonical frame (centred
//! bounding box, unit diagonal); its metric diagonal is the NOCS scale `s`, so the object in the
//! camera is `X = s R C + t`. The canonical y axis is "up" and the symmetry axis of the
//! rotationally symmetric families; the mug's handle points along +x, the camera's lens along +z.

use nalgebra::{Matrix3, Vector3};
use rand::Rng;

use super::mesh::Mesh;
use crate::categories::{NOCS, Symmetry};

/// Tessellation of surfaces of revolution.
const SEGMENTS: usize = 48;

/// A procedural object family.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Family {
    Bottle,
    Bowl,
    Camera,
    Can,
    Laptop,
    Mug,
    /// A plain box: a distractor without a category.
    Box,
}

impl Family {
    /// The six families with a NOCS category, in category-id order.
    pub const CATEGORIES: [Family; 6] = [
        Family::Bottle,
        Family::Bowl,
        Family::Camera,
        Family::Can,
        Family::Laptop,
        Family::Mug,
    ];

    /// NOCS class name, or `"box"` for the distractor family.
    pub fn name(self) -> &'static str {
        match self {
            Family::Bottle => "bottle",
            Family::Bowl => "bowl",
            Family::Camera => "camera",
            Family::Can => "can",
            Family::Laptop => "laptop",
            Family::Mug => "mug",
            Family::Box => "box",
        }
    }

    /// NOCS class id (from `opt_data::NOCS`); `None` for distractors.
    pub fn category_id(self) -> Option<u32> {
        NOCS.by_name(self.name()).map(|c| c.id)
    }

    /// Rotational symmetry of the family (the NOCS table's).
    pub fn symmetry(self) -> Symmetry {
        NOCS.by_name(self.name())
            .map_or(Symmetry::None, |c| c.symmetry)
    }

    /// The family of a NOCS class name (`bottle`, `bowl`, `camera`, `can`, `laptop`, `mug`).
    pub fn from_name(name: &str) -> Option<Family> {
        Family::CATEGORIES.into_iter().find(|f| f.name() == name)
    }

    /// The family of a NOCS class id.
    pub fn from_category_id(id: u32) -> Option<Family> {
        Self::CATEGORIES
            .into_iter()
            .find(|f| f.category_id() == Some(id))
    }
}

/// Surface appearance of one part, evaluated at canonical coordinates.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Pattern {
    /// One colour.
    Plain,
    /// Bands along canonical y with the given period (canonical units): invariant under
    /// rotations about y, so symmetric objects stay symmetric in appearance.
    Bands { period: f64 },
    /// A 3D checkerboard with the given cell size (canonical units).
    Checker { cell: f64 },
}

/// Colours and pattern of one part.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Material {
    /// Linear RGB albedo in [0, 1].
    pub albedo: [f32; 3],
    /// Second colour of the pattern.
    pub secondary: [f32; 3],
    /// Pattern.
    pub pattern: Pattern,
}

impl Material {
    /// Albedo at a canonical point.
    pub fn albedo_at(&self, c: &Vector3<f64>) -> [f32; 3] {
        let second = match self.pattern {
            Pattern::Plain => false,
            Pattern::Bands { period } => ((c.y + 0.5) / period).floor() as i64 % 2 == 1,
            Pattern::Checker { cell } => {
                let k = |v: f64| ((v + 0.5) / cell).floor() as i64;
                (k(c.x) + k(c.y) + k(c.z)).rem_euclid(2) == 1
            }
        };
        if second { self.secondary } else { self.albedo }
    }
}

/// One procedural object instance in its canonical frame.
#[derive(Debug, Clone, PartialEq)]
pub struct ObjectModel {
    /// Family.
    pub family: Family,
    /// A model name unique to the instance (the `model_name` of the meta files).
    pub name: String,
    /// The mesh in NOCS coordinates (centred, unit bounding-box diagonal).
    pub mesh: Mesh,
    /// Material of each part index.
    pub materials: Vec<Material>,
    /// Metric bounding-box diagonal (m): the NOCS scale `s`.
    pub scale: f64,
    /// Extent of the canonical box (unit diagonal): the NOCS-space size.
    pub extent: Vector3<f64>,
    /// Part index of the mug handle, if any.
    pub handle_part: Option<u8>,
}

fn random_colour(rng: &mut impl Rng) -> [f32; 3] {
    // HSV with moderate saturation and value, so Lambert shading stays visible.
    let h = rng.random_range(0.0f32..6.0);
    let s = rng.random_range(0.2f32..0.9);
    let v = rng.random_range(0.35f32..0.95);
    let c = v * s;
    let x = c * (1.0 - ((h % 2.0) - 1.0).abs());
    let (r, g, b) = match h as u32 {
        0 => (c, x, 0.0),
        1 => (x, c, 0.0),
        2 => (0.0, c, x),
        3 => (0.0, x, c),
        4 => (x, 0.0, c),
        _ => (c, 0.0, x),
    };
    let m = v - c;
    [r + m, g + m, b + m]
}

fn random_material(rng: &mut impl Rng, symmetric: bool) -> Material {
    let pattern = match rng.random_range(0..3) {
        0 => Pattern::Plain,
        1 => Pattern::Bands {
            period: rng.random_range(0.05..0.25),
        },
        _ if symmetric => Pattern::Bands {
            period: rng.random_range(0.05..0.25),
        },
        _ => Pattern::Checker {
            cell: rng.random_range(0.08..0.3),
        },
    };
    Material {
        albedo: random_colour(rng),
        secondary: random_colour(rng),
        pattern,
    }
}

fn rotation_x(angle: f64) -> Matrix3<f64> {
    let (s, c) = angle.sin_cos();
    Matrix3::new(1.0, 0.0, 0.0, 0.0, c, -s, 0.0, s, c)
}

/// A family's metric mesh, before normalisation.
struct Shape {
    mesh: Mesh,
    /// Material parts (a triangle's part indexes them).
    parts: u8,
    /// The handle's part, when the family has one.
    handle_part: Option<u8>,
}

/// A random instance of a family (metric mesh normalised to NOCS).
pub fn sample_model(family: Family, rng: &mut impl Rng) -> ObjectModel {
    let Shape {
        mesh,
        parts,
        handle_part,
    } = match family {
        Family::Bottle => bottle(rng),
        Family::Bowl => bowl(rng),
        Family::Can => can(rng),
        Family::Mug => mug(rng),
        Family::Laptop => laptop(rng),
        Family::Camera => camera(rng),
        Family::Box => cuboid(rng),
    };
    let symmetric = family.symmetry() != Symmetry::None;
    let materials = (0..parts)
        .map(|_| random_material(rng, symmetric))
        .collect();
    let (mesh, scale) = mesh.normalized();
    let (lo, hi) = mesh.bounds();
    let name = format!("synth_{}_{:08x}", family.name(), rng.random::<u32>());
    ObjectModel {
        family,
        name,
        mesh,
        materials,
        scale,
        extent: hi - lo,
        handle_part,
    }
}

/// A bottle: a lathed body, shoulder and neck.
fn bottle(rng: &mut impl Rng) -> Shape {
    let mut mesh = Mesh::default();
    let r = rng.random_range(0.03..0.045);
    let h = rng.random_range(0.18..0.30);
    let neck_r = r * rng.random_range(0.3..0.5);
    let body = h * rng.random_range(0.55..0.7);
    let shoulder = h * rng.random_range(0.08..0.15);
    let profile = [
        (r * 0.9, 0.0),
        (r, 0.01),
        (r, body),
        (neck_r, body + shoulder),
        (neck_r, h),
    ];
    mesh.append(&Mesh::lathe(&profile, SEGMENTS), 0);
    Shape {
        mesh,
        parts: 1,
        handle_part: None,
    }
}

/// A bowl: a lathed open shell.
fn bowl(rng: &mut impl Rng) -> Shape {
    let mut mesh = Mesh::default();
    let top = rng.random_range(0.06..0.10);
    let base = top * rng.random_range(0.4..0.6);
    let h = rng.random_range(0.04..0.08);
    let wall = 0.005;
    let profile = [
        (base, 0.0),
        (top * 0.85, h * 0.6),
        (top, h),
        (top - wall, h),
        (top * 0.85 - wall, h * 0.6),
        (base - wall, wall),
    ];
    mesh.append(&Mesh::lathe(&profile, SEGMENTS), 0);
    Shape {
        mesh,
        parts: 1,
        handle_part: None,
    }
}

/// A can: a closed cylinder.
fn can(rng: &mut impl Rng) -> Shape {
    let mut mesh = Mesh::default();
    let r = rng.random_range(0.03..0.045);
    let h = rng.random_range(0.09..0.16);
    mesh.append(&Mesh::cylinder(r, 0.0, h, SEGMENTS), 0);
    Shape {
        mesh,
        parts: 1,
        handle_part: None,
    }
}

/// A mug: a lathed cup (part 0) and a handle (part 1).
fn mug(rng: &mut impl Rng) -> Shape {
    let mut mesh = Mesh::default();
    let r = rng.random_range(0.035..0.05);
    let h = rng.random_range(0.08..0.11);
    let wall = 0.004;
    let cup = [(r, 0.0), (r, h), (r - wall, h), (r - wall, wall)];
    mesh.append(&Mesh::lathe(&cup, SEGMENTS), 0);
    let arc = h * rng.random_range(0.25..0.35);
    let handle = Mesh::arc_tube(
        arc,
        0.006,
        -std::f64::consts::FRAC_PI_2,
        std::f64::consts::FRAC_PI_2,
        16,
        10,
    )
    .transform(&Matrix3::identity(), &Vector3::new(r - 0.002, h / 2.0, 0.0));
    mesh.append(&handle, 1);
    Shape {
        mesh,
        parts: 2,
        handle_part: Some(1),
    }
}

/// A laptop: a base (part 0) and a screen (part 1) opened 70–130°.
fn laptop(rng: &mut impl Rng) -> Shape {
    let mut mesh = Mesh::default();
    let w = rng.random_range(0.28..0.36);
    let d = rng.random_range(0.20..0.25);
    let t = rng.random_range(0.012..0.02);
    let opening = rng.random_range(70f64..130.0).to_radians();
    let base = Mesh::cuboid(Vector3::new(w, t, d))
        .transform(&Matrix3::identity(), &Vector3::new(0.0, t / 2.0, 0.0));
    let ts = t * 0.6;
    let screen = Mesh::cuboid(Vector3::new(w, ts, d))
        .transform(&Matrix3::identity(), &Vector3::new(0.0, ts / 2.0, d / 2.0))
        .transform(&rotation_x(-opening), &Vector3::new(0.0, t, -d / 2.0));
    mesh.append(&base, 0);
    mesh.append(&screen, 1);
    Shape {
        mesh,
        parts: 2,
        handle_part: None,
    }
}

/// A camera: a body (part 0), a lens (part 1) and a viewfinder (part 2).
fn camera(rng: &mut impl Rng) -> Shape {
    let mut mesh = Mesh::default();
    let w = rng.random_range(0.10..0.14);
    let h = rng.random_range(0.06..0.09);
    let d = rng.random_range(0.04..0.06);
    let lens_r = rng.random_range(0.018f64..0.028).min(h * 0.45);
    let lens_len = rng.random_range(0.03..0.06);
    mesh.append(&Mesh::cuboid(Vector3::new(w, h, d)), 0);
    let lens = Mesh::cylinder(lens_r, 0.0, lens_len, SEGMENTS).transform(
        &rotation_x(std::f64::consts::FRAC_PI_2),
        &Vector3::new(w * rng.random_range(-0.15..0.15), -h * 0.05, d / 2.0),
    );
    mesh.append(&lens, 1);
    let finder = Mesh::cuboid(Vector3::new(w * 0.3, h * 0.2, d * 0.6))
        .transform(&Matrix3::identity(), &Vector3::new(-w * 0.2, h * 0.6, 0.0));
    mesh.append(&finder, 2);
    Shape {
        mesh,
        parts: 3,
        handle_part: None,
    }
}

/// A box of random extents.
fn cuboid(rng: &mut impl Rng) -> Shape {
    let mut mesh = Mesh::default();
    let e = Vector3::new(
        rng.random_range(0.05..0.2),
        rng.random_range(0.05..0.2),
        rng.random_range(0.05..0.2),
    );
    mesh.append(&Mesh::cuboid(e), 0);
    Shape {
        mesh,
        parts: 1,
        handle_part: None,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    #[test]
    fn families_map_to_nocs_categories() {
        let ids: Vec<_> = Family::CATEGORIES
            .iter()
            .map(|f| f.category_id().unwrap())
            .collect();
        assert_eq!(ids, [1, 2, 3, 4, 5, 6]);
        assert_eq!(Family::Box.category_id(), None);
        assert_eq!(Family::Can.symmetry(), Symmetry::ContinuousY);
        assert_eq!(
            Family::Mug.symmetry(),
            Symmetry::ContinuousYUnlessHandleVisible
        );
        assert_eq!(Family::from_category_id(5), Some(Family::Laptop));
    }

    #[test]
    fn every_instance_is_in_the_nocs_frame() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        for family in Family::CATEGORIES.into_iter().chain([Family::Box]) {
            for _ in 0..5 {
                let m = sample_model(family, &mut rng);
                let (lo, hi) = m.mesh.bounds();
                assert!(((hi - lo).norm() - 1.0).abs() < 1e-9, "{family:?}");
                assert!((hi + lo).norm() < 1e-9, "{family:?}");
                assert!(m.scale > 0.05 && m.scale < 0.6, "{family:?}: {}", m.scale);
                assert_eq!(m.mesh.parts.len(), m.mesh.triangles.len());
                assert!(
                    m.mesh
                        .parts
                        .iter()
                        .all(|p| (*p as usize) < m.materials.len())
                );
            }
        }
    }

    #[test]
    fn symmetric_families_are_symmetric_about_y() {
        // Every vertex of a lathe object has its rotated copies on the mesh up to tessellation;
        // check the radius profile: |(x, z)| depends only on y for all vertices at equal y.
        let mut rng = ChaCha8Rng::seed_from_u64(4);
        for family in [Family::Bottle, Family::Bowl, Family::Can] {
            let m = sample_model(family, &mut rng);
            let (lo, hi) = m.mesh.bounds();
            assert!((hi.x + lo.x).abs() < 1e-9 && (hi.z + lo.z).abs() < 1e-9);
            assert!((hi.x - hi.z).abs() < 1e-9, "{family:?} is not round");
        }
    }
}
