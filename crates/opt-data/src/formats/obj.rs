//! Wavefront OBJ meshes (NOCS ships its object models as OBJ): `v` vertices and `f` faces
//! (`i`, `i/t`, `i//n`, `i/t/n`, negative indices relative to the end; polygons fanned);
//! everything else (normals, texture coordinates, groups, materials) is ignored.

use std::path::Path;

use nalgebra::Vector3;

use super::error::{DataError, inconsistent, io, parse};
use super::ply::Mesh;

/// Reads an OBJ file into a triangle mesh (vertices in the file's unit).
pub fn read_obj(path: &Path) -> Result<Mesh, DataError> {
    let text = std::fs::read_to_string(path).map_err(|e| io(path, e))?;
    let mut vertices = Vec::new();
    let mut faces = Vec::new();
    for (n, line) in text.lines().enumerate() {
        let err = |m: String| parse(path, n + 1, m);
        let mut fields = line.split_whitespace();
        match fields.next() {
            Some("v") => {
                let xyz: Vec<f64> = fields
                    .take(3)
                    .map(|f| {
                        f.parse::<f64>()
                            .ok()
                            .filter(|v| v.is_finite())
                            .ok_or_else(|| err(format!("vertex coordinate '{f}' is not a number")))
                    })
                    .collect::<Result<_, _>>()?;
                if xyz.len() != 3 {
                    return Err(err("a vertex needs x y z".into()));
                }
                vertices.push(Vector3::new(xyz[0], xyz[1], xyz[2]));
            }
            Some("f") => {
                let corners: Vec<u32> = fields
                    .map(|f| {
                        let index = f.split('/').next().unwrap_or("");
                        let i: i64 = index
                            .parse()
                            .map_err(|_| err(format!("face index '{f}' is not an integer")))?;
                        // 1-based; negative counts back from the last vertex read so far.
                        let resolved = if i > 0 {
                            i - 1
                        } else {
                            vertices.len() as i64 + i
                        };
                        if i == 0 || resolved < 0 || resolved >= vertices.len() as i64 {
                            return Err(err(format!(
                                "face index {i} outside the {} vertices read so far",
                                vertices.len()
                            )));
                        }
                        Ok(resolved as u32)
                    })
                    .collect::<Result<_, _>>()?;
                if corners.len() < 3 {
                    return Err(err("a face needs at least 3 vertices".into()));
                }
                for k in 1..corners.len() - 1 {
                    faces.push([corners[0], corners[k], corners[k + 1]]);
                }
            }
            _ => {}
        }
    }
    if vertices.is_empty() {
        return Err(inconsistent(path, "no vertex ('v' line)"));
    }
    Ok(Mesh { vertices, faces })
}

/// Reads an object model by its extension: `.ply` or `.obj`. A model without vertices is an
/// error (the pose metrics would score any error on it as perfect or as failed).
pub fn read_mesh(path: &Path) -> Result<Mesh, DataError> {
    let mesh = match path.extension().and_then(|e| e.to_str()) {
        Some(e) if e.eq_ignore_ascii_case("obj") => read_obj(path)?,
        _ => super::read_ply(path)?,
    };
    if mesh.vertices.is_empty() {
        return Err(inconsistent(path, "the object model has no vertices"));
    }
    Ok(mesh)
}

/// `dir/stem.ply`, else `dir/stem.obj` (the first that exists; the PLY path when neither does,
/// so the error names what BOP expects).
pub fn model_file(dir: &Path, stem: &str) -> std::path::PathBuf {
    let ply = dir.join(format!("{stem}.ply"));
    let obj = dir.join(format!("{stem}.obj"));
    if !ply.is_file() && obj.is_file() {
        obj
    } else {
        ply
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn reads_vertices_and_fans_polygons_in_every_index_form() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("quad.obj");
        std::fs::write(
            &path,
            "# a unit square and a triangle\nmtllib x.mtl\nv 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\n\
             vn 0 0 1\nvt 0 0\nf 1/1/1 2/1/1 3//1 4\nv 0 0 1\nf -1 1 2\n",
        )
        .unwrap();
        let mesh = read_obj(&path).unwrap();
        assert_eq!(mesh.vertices.len(), 5);
        assert_eq!(mesh.faces, vec![[0, 1, 2], [0, 2, 3], [4, 0, 1]]);
        assert_eq!(read_mesh(&path).unwrap(), mesh);
        assert_eq!(model_file(dir.path(), "quad"), path);
    }

    #[test]
    fn bad_lines_name_the_file_and_line() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("bad.obj");
        std::fs::write(&path, "v 0 0 0\nv 1 0 0\nf 1 2 3\n").unwrap();
        let e = read_obj(&path).unwrap_err().to_string();
        assert!(
            e.contains("bad.obj") && e.contains('3') && e.contains("outside"),
            "{e}"
        );
        std::fs::write(&path, "v 0 zero 0\n").unwrap();
        let e = read_obj(&path).unwrap_err().to_string();
        assert!(e.contains("'zero'"), "{e}");
        std::fs::write(&path, "# nothing\n").unwrap();
        assert!(
            read_obj(&path)
                .unwrap_err()
                .to_string()
                .contains("no vertex")
        );
    }
}
