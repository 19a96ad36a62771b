//! Triangle meshes of the procedural objects, built in metric object coordinates and then
//! normalised to the NOCS canonical frame.

use nalgebra::{Matrix3, Vector3};

/// A triangle mesh whose triangles carry a part index (for materials, and for the mug handle).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Mesh {
    /// Vertex positions.
    pub positions: Vec<Vector3<f64>>,
    /// Vertex indices of each triangle.
    pub triangles: Vec<[u32; 3]>,
    /// Part index of each triangle.
    pub parts: Vec<u8>,
}

impl Mesh {
    /// Appends another mesh, with all its triangles in `part`.
    pub fn append(&mut self, other: &Mesh, part: u8) {
        let offset = self.positions.len() as u32;
        self.positions.extend_from_slice(&other.positions);
        self.triangles
            .extend(other.triangles.iter().map(|t| t.map(|i| i + offset)));
        self.parts
            .extend(std::iter::repeat_n(part, other.triangles.len()));
    }

    /// Applies `p ↦ R p + t` to every vertex.
    pub fn transform(mut self, rotation: &Matrix3<f64>, translation: &Vector3<f64>) -> Self {
        for p in &mut self.positions {
            *p = rotation * *p + translation;
        }
        self
    }

    /// Axis-aligned bounds `(min, max)`.
    pub fn bounds(&self) -> (Vector3<f64>, Vector3<f64>) {
        self.positions.iter().fold(
            (
                Vector3::repeat(f64::INFINITY),
                Vector3::repeat(f64::NEG_INFINITY),
            ),
            |(lo, hi), p| (lo.inf(p), hi.sup(p)),
        )
    }

    /// The NOCS normalisation: centre the bounding box at the origin and scale it to a unit
    /// diagonal. Returns the normalised mesh and the metric diagonal (the NOCS scale `s`).
    pub fn normalized(mut self) -> (Self, f64) {
        let (lo, hi) = self.bounds();
        let centre = (lo + hi) / 2.0;
        let diagonal = (hi - lo).norm();
        for p in &mut self.positions {
            *p = (*p - centre) / diagonal;
        }
        (self, diagonal)
    }

    /// Surface of revolution about the y axis of a profile `(radius, y)` listed bottom to top,
    /// with `segments` steps; ends with a positive radius are closed by a fan.
    pub fn lathe(profile: &[(f64, f64)], segments: usize) -> Self {
        let mut mesh = Mesh::default();
        let ring = segments as u32;
        for &(r, y) in profile {
            for k in 0..segments {
                let a = std::f64::consts::TAU * k as f64 / segments as f64;
                mesh.positions
                    .push(Vector3::new(r * a.cos(), y, r * a.sin()));
            }
        }
        for i in 0..profile.len().saturating_sub(1) as u32 {
            for k in 0..ring {
                let (a, b) = (i * ring + k, i * ring + (k + 1) % ring);
                let (c, d) = (a + ring, b + ring);
                mesh.triangles.push([a, b, d]);
                mesh.triangles.push([a, d, c]);
            }
        }
        for (ring_index, (r, y)) in [
            (0, profile[0]),
            (profile.len() - 1, profile[profile.len() - 1]),
        ] {
            if r > 0.0 {
                let centre = mesh.positions.len() as u32;
                mesh.positions.push(Vector3::new(0.0, y, 0.0));
                let base = ring_index as u32 * ring;
                for k in 0..ring {
                    mesh.triangles
                        .push([centre, base + k, base + (k + 1) % ring]);
                }
            }
        }
        mesh.parts = vec![0; mesh.triangles.len()];
        mesh
    }

    /// An axis-aligned box centred at the origin with the given full extents.
    pub fn cuboid(extent: Vector3<f64>) -> Self {
        let h = extent / 2.0;
        let positions = (0..8)
            .map(|i| {
                Vector3::new(
                    if i & 1 == 0 { -h.x } else { h.x },
                    if i & 2 == 0 { -h.y } else { h.y },
                    if i & 4 == 0 { -h.z } else { h.z },
                )
            })
            .collect();
        let quads = [
            [0, 1, 3, 2],
            [4, 6, 7, 5],
            [0, 4, 5, 1],
            [2, 3, 7, 6],
            [0, 2, 6, 4],
            [1, 5, 7, 3],
        ];
        let triangles = quads
            .iter()
            .flat_map(|q| [[q[0], q[1], q[2]], [q[0], q[2], q[3]]])
            .collect::<Vec<_>>();
        let parts = vec![0; triangles.len()];
        Self {
            positions,
            triangles,
            parts,
        }
    }

    /// A closed cylinder about the y axis from `y0` to `y1`.
    pub fn cylinder(radius: f64, y0: f64, y1: f64, segments: usize) -> Self {
        Self::lathe(&[(radius, y0), (radius, y1)], segments)
    }

    /// A tube of radius `tube` swept along a circular arc of radius `radius` in the x-y plane,
    /// centred at the origin, from angle `a0` to `a1` (radians, from +x towards +y).
    pub fn arc_tube(radius: f64, tube: f64, a0: f64, a1: f64, steps: usize, sides: usize) -> Self {
        let mut mesh = Mesh::default();
        for i in 0..=steps {
            let a = a0 + (a1 - a0) * i as f64 / steps as f64;
            let centre = Vector3::new(radius * a.cos(), radius * a.sin(), 0.0);
            let radial = Vector3::new(a.cos(), a.sin(), 0.0);
            for k in 0..sides {
                let b = std::f64::consts::TAU * k as f64 / sides as f64;
                mesh.positions
                    .push(centre + tube * (b.cos() * radial + b.sin() * Vector3::z()));
            }
        }
        let s = sides as u32;
        for i in 0..steps as u32 {
            for k in 0..s {
                let (a, b) = (i * s + k, i * s + (k + 1) % s);
                mesh.triangles.push([a, b, b + s]);
                mesh.triangles.push([a, b + s, a + s]);
            }
        }
        mesh.parts = vec![0; mesh.triangles.len()];
        mesh
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn normalisation_gives_a_centred_unit_diagonal() {
        let (mesh, s) = Mesh::cuboid(Vector3::new(0.3, 0.4, 1.2))
            .transform(&Matrix3::identity(), &Vector3::new(5.0, 1.0, 0.0))
            .normalized();
        let (lo, hi) = mesh.bounds();
        assert!(((hi - lo).norm() - 1.0).abs() < 1e-12);
        assert!((hi + lo).norm() < 1e-12);
        assert!((s - 1.3).abs() < 1e-12);
    }

    #[test]
    fn lathe_closes_its_ends() {
        let m = Mesh::cylinder(1.0, 0.0, 2.0, 16);
        assert_eq!(m.triangles.len(), 16 * 2 + 16 * 2);
        assert_eq!(m.parts.len(), m.triangles.len());
        let (lo, hi) = m.bounds();
        assert!((hi.y - 2.0).abs() < 1e-12 && lo.y.abs() < 1e-12);
    }
}
