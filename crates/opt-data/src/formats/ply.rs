//! PLY meshes (ASCII and binary little/big endian) as BOP and the object-model folders ship
//! them: vertices, optional per-vertex normals and colours ignored, triangles (larger polygons
//! are fanned).

use std::path::Path;

use nalgebra::Vector3;

use super::error::{DataError, io, parse, whole_u32};

/// A triangle mesh.
#[derive(Debug, Clone, PartialEq)]
pub struct Mesh {
    /// Vertices in the file's unit (BOP: millimetres).
    pub vertices: Vec<Vector3<f64>>,
    /// Triangles as vertex indices.
    pub faces: Vec<[u32; 3]>,
}

#[derive(Debug, Clone, Copy, PartialEq)]
enum Scalar {
    I8,
    U8,
    I16,
    U16,
    I32,
    U32,
    F32,
    F64,
}

impl Scalar {
    fn parse(s: &str) -> Option<Self> {
        Some(match s {
            "char" | "int8" => Scalar::I8,
            "uchar" | "uint8" => Scalar::U8,
            "short" | "int16" => Scalar::I16,
            "ushort" | "uint16" => Scalar::U16,
            "int" | "int32" => Scalar::I32,
            "uint" | "uint32" => Scalar::U32,
            "float" | "float32" => Scalar::F32,
            "double" | "float64" => Scalar::F64,
            _ => return None,
        })
    }
    fn size(self) -> usize {
        match self {
            Scalar::I8 | Scalar::U8 => 1,
            Scalar::I16 | Scalar::U16 => 2,
            Scalar::I32 | Scalar::U32 | Scalar::F32 => 4,
            Scalar::F64 => 8,
        }
    }
}

#[derive(Debug, Clone)]
enum Property {
    Scalar(String, Scalar),
    List(String, Scalar, Scalar),
}

#[derive(Debug, Clone)]
struct Element {
    name: String,
    count: usize,
    properties: Vec<Property>,
}

#[derive(Debug, Clone, Copy, PartialEq)]
enum Format {
    Ascii,
    BinaryLittle,
    BinaryBig,
}

/// Reads a PLY file (ASCII or binary, either byte order): its vertices and faces (polygons
/// fanned into triangles).
pub fn read_ply(path: &Path) -> Result<Mesh, DataError> {
    let bytes = std::fs::read(path).map_err(|e| io(path, e))?;
    let header_end = bytes
        .windows(11)
        .position(|w| w == b"end_header\n")
        .or_else(|| {
            bytes
                .windows(12)
                .position(|w| w == b"end_header\r\n")
                .map(|p| p + 1)
        })
        .ok_or_else(|| parse(path, 1, "no 'end_header'"))?;
    let body_start = header_end + 11;
    let header = std::str::from_utf8(&bytes[..header_end])
        .map_err(|_| parse(path, 1, "header is not text"))?;
    let (format, elements) = read_header(path, header)?;
    check_header(path, format, &elements, bytes.len() - body_start)?;
    let mut reader = Body {
        bytes: &bytes[body_start..],
        pos: 0,
        format,
        tokens: None,
    };
    if format == Format::Ascii {
        let text =
            std::str::from_utf8(reader.bytes).map_err(|_| parse(path, 1, "body is not text"))?;
        reader.tokens = Some(
            text.split_whitespace()
                .map(str::to_string)
                .collect::<Vec<_>>()
                .into_iter(),
        );
    }
    let mesh = read_body(path, &mut reader, &elements)?;
    let n = mesh.vertices.len() as u32;
    if let Some(bad) = mesh.faces.iter().flatten().find(|i| **i >= n) {
        return Err(parse(
            path,
            1,
            format!("face index {bad} out of range ({n} vertices)"),
        ));
    }
    Ok(mesh)
}

/// The header's format and elements (with their properties), errors naming the line.
fn read_header(path: &Path, header: &str) -> Result<(Format, Vec<Element>), DataError> {
    let mut format = None;
    let mut elements: Vec<Element> = Vec::new();
    for (i, line) in header.lines().enumerate() {
        let parts: Vec<&str> = line.split_whitespace().collect();
        match parts.as_slice() {
            ["ply"] | [] => {}
            ["comment", ..] | ["obj_info", ..] => {}
            ["format", f, _] => {
                format = Some(match *f {
                    "ascii" => Format::Ascii,
                    "binary_little_endian" => Format::BinaryLittle,
                    "binary_big_endian" => Format::BinaryBig,
                    other => {
                        return Err(parse(path, i + 1, format!("unknown PLY format '{other}'")));
                    }
                })
            }
            ["element", name, count] => elements.push(Element {
                name: name.to_string(),
                count: count
                    .parse()
                    .map_err(|_| parse(path, i + 1, format!("bad element count '{count}'")))?,
                properties: Vec::new(),
            }),
            ["property", "list", n, t, name] => {
                let (n, t) = (
                    Scalar::parse(n)
                        .ok_or_else(|| parse(path, i + 1, format!("unknown type '{n}'")))?,
                    Scalar::parse(t)
                        .ok_or_else(|| parse(path, i + 1, format!("unknown type '{t}'")))?,
                );
                elements
                    .last_mut()
                    .ok_or_else(|| parse(path, i + 1, "property before any element"))?
                    .properties
                    .push(Property::List(name.to_string(), n, t));
            }
            ["property", t, name] => {
                let t = Scalar::parse(t)
                    .ok_or_else(|| parse(path, i + 1, format!("unknown type '{t}'")))?;
                elements
                    .last_mut()
                    .ok_or_else(|| parse(path, i + 1, "property before any element"))?
                    .properties
                    .push(Property::Scalar(name.to_string(), t));
            }
            _ => {
                return Err(parse(
                    path,
                    i + 1,
                    format!("unexpected header line '{line}'"),
                ));
            }
        }
    }
    let format = format.ok_or_else(|| parse(path, 2, "no 'format' line"))?;
    Ok((format, elements))
}

/// Refuses a header the body cannot hold (each element needs at least one value per property,
/// a list at least its count) before anything is allocated, and a vertex without x, y and z.
fn check_header(
    path: &Path,
    format: Format,
    elements: &[Element],
    body_len: usize,
) -> Result<(), DataError> {
    let mut least = 0usize;
    for e in elements {
        if e.count > 0 && e.properties.is_empty() {
            return Err(parse(
                path,
                1,
                format!(
                    "element '{}' has {} items but no properties",
                    e.name, e.count
                ),
            ));
        }
        let per_item: usize = e
            .properties
            .iter()
            .map(|p| match (format, p) {
                (Format::Ascii, _) => 2, // a digit and a separator
                (_, Property::Scalar(_, t)) => t.size(),
                (_, Property::List(_, n, _)) => n.size(),
            })
            .sum();
        least = least.saturating_add(e.count.saturating_mul(per_item));
    }
    if least > body_len + 1 {
        return Err(parse(
            path,
            1,
            format!("the header announces at least {least} bytes of data, the file has {body_len}"),
        ));
    }
    if let Some(v) = elements.iter().find(|e| e.name == "vertex") {
        for axis in ["x", "y", "z"] {
            if !v
                .properties
                .iter()
                .any(|p| matches!(p, Property::Scalar(n, _) if n == axis))
            {
                return Err(parse(
                    path,
                    1,
                    format!("vertex element has no '{axis}' property"),
                ));
            }
        }
    }
    Ok(())
}

/// The body's vertices and faces, element by element.
fn read_body(path: &Path, reader: &mut Body<'_>, elements: &[Element]) -> Result<Mesh, DataError> {
    let mut mesh = Mesh {
        vertices: Vec::new(),
        faces: Vec::new(),
    };
    for element in elements {
        for _ in 0..element.count {
            let mut xyz = [0.0f64; 3];
            for p in &element.properties {
                match p {
                    Property::Scalar(name, t) => {
                        let v = reader.scalar(*t).ok_or_else(|| {
                            parse(path, 1, format!("{} data ends early", element.name))
                        })?;
                        if element.name == "vertex" {
                            match name.as_str() {
                                "x" => xyz[0] = v,
                                "y" => xyz[1] = v,
                                "z" => xyz[2] = v,
                                _ => {}
                            }
                        }
                    }
                    Property::List(name, n, t) => {
                        let count = reader.scalar(*n).ok_or_else(|| {
                            parse(path, 1, format!("{} data ends early", element.name))
                        })?;
                        let count = whole_u32(count).ok_or_else(|| {
                            parse(
                                path,
                                1,
                                format!("{} list count {count} is not a count", element.name),
                            )
                        })? as usize;
                        // No preallocation from the file's word: the values must be there.
                        let mut idx = Vec::with_capacity(count.min(16));
                        for _ in 0..count {
                            let v = reader.scalar(*t).ok_or_else(|| {
                                parse(path, 1, format!("{} data ends early", element.name))
                            })?;
                            idx.push(whole_u32(v).ok_or_else(|| {
                                parse(
                                    path,
                                    1,
                                    format!("{} index {v} is not an index", element.name),
                                )
                            })?);
                        }
                        if element.name == "face"
                            && (name == "vertex_indices" || name == "vertex_index")
                        {
                            for k in 1..idx.len().saturating_sub(1) {
                                mesh.faces.push([idx[0], idx[k], idx[k + 1]]);
                            }
                        }
                    }
                }
            }
            if element.name == "vertex" {
                if xyz.iter().any(|v| !v.is_finite()) {
                    return Err(parse(
                        path,
                        1,
                        format!("vertex {} is not finite: {xyz:?}", mesh.vertices.len()),
                    ));
                }
                mesh.vertices.push(Vector3::new(xyz[0], xyz[1], xyz[2]));
            }
        }
    }
    Ok(mesh)
}

struct Body<'a> {
    bytes: &'a [u8],
    pos: usize,
    format: Format,
    tokens: Option<std::vec::IntoIter<String>>,
}

impl Body<'_> {
    fn scalar(&mut self, t: Scalar) -> Option<f64> {
        if let Some(tokens) = &mut self.tokens {
            return tokens.next()?.parse().ok();
        }
        let n = t.size();
        let raw = self.bytes.get(self.pos..self.pos + n)?;
        self.pos += n;
        let mut b = [0u8; 8];
        b[..n].copy_from_slice(raw);
        if self.format == Format::BinaryBig {
            b[..n].reverse();
        }
        Some(match t {
            Scalar::I8 => b[0] as i8 as f64,
            Scalar::U8 => b[0] as f64,
            Scalar::I16 => i16::from_le_bytes([b[0], b[1]]) as f64,
            Scalar::U16 => u16::from_le_bytes([b[0], b[1]]) as f64,
            Scalar::I32 => i32::from_le_bytes([b[0], b[1], b[2], b[3]]) as f64,
            Scalar::U32 => u32::from_le_bytes([b[0], b[1], b[2], b[3]]) as f64,
            Scalar::F32 => f32::from_le_bytes([b[0], b[1], b[2], b[3]]) as f64,
            Scalar::F64 => f64::from_le_bytes(b),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn binary_and_ascii_give_the_same_mesh() {
        let dir = tempfile::tempdir().unwrap();
        let ascii = "ply\nformat ascii 1.0\nelement vertex 4\nproperty float x\nproperty float y\nproperty float z\nelement face 1\nproperty list uchar int vertex_indices\nend_header\n0 0 0\n1 0 0\n1 1 0\n0 1 0\n4 0 1 2 3\n";
        let a = dir.path().join("a.ply");
        std::fs::write(&a, ascii).unwrap();
        let mut bin = b"ply\nformat binary_little_endian 1.0\nelement vertex 4\nproperty float x\nproperty float y\nproperty float z\nelement face 1\nproperty list uchar int vertex_indices\nend_header\n".to_vec();
        for v in [[0f32, 0., 0.], [1., 0., 0.], [1., 1., 0.], [0., 1., 0.]] {
            for c in v {
                bin.extend(c.to_le_bytes());
            }
        }
        bin.push(4);
        for i in [0i32, 1, 2, 3] {
            bin.extend(i.to_le_bytes());
        }
        let b = dir.path().join("b.ply");
        std::fs::write(&b, bin).unwrap();
        let (ma, mb) = (read_ply(&a).unwrap(), read_ply(&b).unwrap());
        assert_eq!(ma, mb);
        assert_eq!(ma.faces, vec![[0, 1, 2], [0, 2, 3]]);
        std::fs::write(&a, ascii.replace("4 0 1 2 3", "3 0 1 9")).unwrap();
        assert!(
            read_ply(&a)
                .unwrap_err()
                .to_string()
                .contains("out of range")
        );
    }
}
