//! TensorBoard event files, written directly: `tensorboard --logdir RUN_DIR` shows every scalar
//! the loop logs.
//!
//! The format is TensorFlow's TFRecord of `Event` protocol buffers: each record is
//! `u64 length | u32 masked_crc32c(length) | data | u32 masked_crc32c(data)` (little endian), the
//! first event carries `file_version = "brain.Event:2"`, and each scalar is an
//! `Event { wall_time, step, summary { value { tag, simple_value } } }`.

use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};
use std::time::{SystemTime, UNIX_EPOCH};

/// Appends scalar events to one `events.out.tfevents.*` file.
pub struct EventWriter {
    path: PathBuf,
    out: BufWriter<File>,
}

impl EventWriter {
    /// Creates a new event file in `dir` (a resumed run adds a file; TensorBoard reads them all).
    pub fn create(dir: &Path) -> std::io::Result<Self> {
        let now = wall_time();
        let path = dir.join(format!(
            "events.out.tfevents.{}.opt-pose.{}",
            now as u64,
            std::process::id()
        ));
        let mut writer = Self {
            out: BufWriter::new(File::create(&path)?),
            path,
        };
        let mut event = Vec::new();
        put_double(&mut event, 1, now);
        put_bytes(&mut event, 3, b"brain.Event:2");
        writer.record(&event)?;
        writer.out.flush()?;
        Ok(writer)
    }

    /// The file written.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Writes one event holding `values` (tag, value) at `step`, and flushes it.
    pub fn scalars(&mut self, step: u64, values: &[(String, f64)]) -> std::io::Result<()> {
        if values.is_empty() {
            return Ok(());
        }
        let mut summary = Vec::new();
        for (tag, value) in values {
            let mut v = Vec::new();
            put_bytes(&mut v, 1, tag.as_bytes());
            put_tag(&mut v, 2, 5);
            v.extend_from_slice(&(*value as f32).to_le_bytes());
            put_bytes(&mut summary, 1, &v);
        }
        let mut event = Vec::new();
        put_double(&mut event, 1, wall_time());
        put_tag(&mut event, 2, 0);
        put_varint(&mut event, step);
        put_bytes(&mut event, 5, &summary);
        self.record(&event)?;
        self.out.flush()
    }

    fn record(&mut self, data: &[u8]) -> std::io::Result<()> {
        let len = (data.len() as u64).to_le_bytes();
        self.out.write_all(&len)?;
        self.out.write_all(&masked_crc32c(&len).to_le_bytes())?;
        self.out.write_all(data)?;
        self.out.write_all(&masked_crc32c(data).to_le_bytes())
    }
}

/// The scalars of a metrics.jsonl line under TensorBoard tags: validation metrics as
/// `eval/<name>` and, per class, `eval_per_class/<class>/<name>`, training terms as they are
/// logged (`loss_camera`, `lr_heads`, ...).
pub fn scalars_of_line(line: &serde_json::Value) -> Vec<(String, f64)> {
    let mut out = Vec::new();
    let Some(map) = line.as_object() else {
        return out;
    };
    for (key, value) in map {
        match (key.as_str(), value) {
            ("step" | "eta_s", _) => {}
            ("eval", serde_json::Value::Object(eval)) => {
                for (k, v) in eval {
                    if let Some(x) = v.as_f64() {
                        out.push((format!("eval/{k}"), x));
                    }
                }
            }
            ("per_class", serde_json::Value::Object(classes)) => {
                for (class, row) in classes {
                    for (k, v) in row.as_object().into_iter().flatten() {
                        if let Some(x) = v.as_f64() {
                            out.push((format!("eval_per_class/{class}/{k}"), x));
                        }
                    }
                }
            }
            (_, v) => {
                if let Some(x) = v.as_f64() {
                    out.push((key.clone(), x));
                }
            }
        }
    }
    out
}

fn wall_time() -> f64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map(|d| d.as_secs_f64())
        .unwrap_or(0.0)
}

fn put_varint(out: &mut Vec<u8>, mut v: u64) {
    while v >= 0x80 {
        out.push((v as u8) | 0x80);
        v >>= 7;
    }
    out.push(v as u8);
}

fn put_tag(out: &mut Vec<u8>, field: u64, wire_type: u64) {
    put_varint(out, (field << 3) | wire_type);
}

fn put_double(out: &mut Vec<u8>, field: u64, v: f64) {
    put_tag(out, field, 1);
    out.extend_from_slice(&v.to_le_bytes());
}

fn put_bytes(out: &mut Vec<u8>, field: u64, bytes: &[u8]) {
    put_tag(out, field, 2);
    put_varint(out, bytes.len() as u64);
    out.extend_from_slice(bytes);
}

/// CRC-32C (Castagnoli), the checksum of TFRecord.
pub fn crc32c(data: &[u8]) -> u32 {
    const TABLE: [u32; 256] = {
        let mut table = [0u32; 256];
        let mut i = 0;
        while i < 256 {
            let mut c = i as u32;
            let mut k = 0;
            while k < 8 {
                c = if c & 1 != 0 {
                    0x82F6_3B78 ^ (c >> 1)
                } else {
                    c >> 1
                };
                k += 1;
            }
            table[i] = c;
            i += 1;
        }
        table
    };
    let mut crc = !0u32;
    for &b in data {
        crc = TABLE[((crc ^ b as u32) & 0xff) as usize] ^ (crc >> 8);
    }
    !crc
}

fn masked_crc32c(data: &[u8]) -> u32 {
    let crc = crc32c(data);
    (crc.rotate_right(15)).wrapping_add(0xa282_ead8)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// (step, scalars, file_version) of one event.
    type Event = (Option<u64>, Vec<(String, f32)>, Option<String>);

    /// A reader for the records and the scalar events, written from the format description.
    fn read_events(bytes: &[u8]) -> Vec<Event> {
        fn varint(b: &[u8], i: &mut usize) -> u64 {
            let (mut v, mut shift) = (0u64, 0);
            loop {
                let byte = b[*i];
                *i += 1;
                v |= ((byte & 0x7f) as u64) << shift;
                if byte < 0x80 {
                    return v;
                }
                shift += 7;
            }
        }
        /// (field, wire type, payload) of each field of a message.
        fn fields(b: &[u8]) -> Vec<(u64, u64, Vec<u8>)> {
            let mut i = 0;
            let mut out = Vec::new();
            while i < b.len() {
                let key = varint(b, &mut i);
                let (field, wire) = (key >> 3, key & 7);
                let payload = match wire {
                    0 => varint(b, &mut i).to_le_bytes().to_vec(),
                    1 => {
                        i += 8;
                        b[i - 8..i].to_vec()
                    }
                    2 => {
                        let n = varint(b, &mut i) as usize;
                        i += n;
                        b[i - n..i].to_vec()
                    }
                    5 => {
                        i += 4;
                        b[i - 4..i].to_vec()
                    }
                    w => panic!("wire type {w}"),
                };
                out.push((field, wire, payload));
            }
            out
        }
        let mut events = Vec::new();
        let mut i = 0;
        while i < bytes.len() {
            let len_bytes = &bytes[i..i + 8];
            let len = u64::from_le_bytes(len_bytes.try_into().unwrap()) as usize;
            let crc = u32::from_le_bytes(bytes[i + 8..i + 12].try_into().unwrap());
            assert_eq!(crc, masked_crc32c(len_bytes), "length checksum");
            let data = &bytes[i + 12..i + 12 + len];
            let crc = u32::from_le_bytes(bytes[i + 12 + len..i + 16 + len].try_into().unwrap());
            assert_eq!(crc, masked_crc32c(data), "data checksum");
            i += 16 + len;
            let (mut step, mut values, mut version) = (None, Vec::new(), None);
            for (field, _, payload) in fields(data) {
                match field {
                    2 => step = Some(u64::from_le_bytes(payload.try_into().unwrap())),
                    3 => version = Some(String::from_utf8(payload).unwrap()),
                    5 => {
                        for (_, _, value) in fields(&payload) {
                            let mut tag = String::new();
                            let mut x = f32::NAN;
                            for (f, _, p) in fields(&value) {
                                match f {
                                    1 => tag = String::from_utf8(p).unwrap(),
                                    2 => x = f32::from_le_bytes(p.try_into().unwrap()),
                                    _ => {}
                                }
                            }
                            values.push((tag, x));
                        }
                    }
                    _ => {}
                }
            }
            events.push((step, values, version));
        }
        events
    }

    #[test]
    fn crc32c_matches_the_standard_check_value() {
        assert_eq!(crc32c(b"123456789"), 0xE306_9283);
        assert_eq!(crc32c(b""), 0);
    }

    #[test]
    fn events_round_trip_through_a_tfrecord_reader() {
        let dir = tempfile::tempdir().unwrap();
        let mut w = EventWriter::create(dir.path()).unwrap();
        let line = serde_json::json!({"step": 300, "objective": 1.5, "eta_s": 3.0,
            "eval": {"rot_deg": 12.25, "10deg5cm": 50.0},
            "per_class": {"mug": {"objects": 3, "rot_deg": 20.5}}});
        let scalars = scalars_of_line(&line);
        w.scalars(300, &scalars).unwrap();
        w.scalars(301, &[("lr_heads".into(), 5e-4)]).unwrap();
        let bytes = std::fs::read(w.path()).unwrap();
        let events = read_events(&bytes);
        assert_eq!(events.len(), 3);
        assert_eq!(events[0].2.as_deref(), Some("brain.Event:2"));
        assert_eq!(events[1].0, Some(300));
        let mut got = events[1].1.clone();
        got.sort_by(|a, b| a.0.cmp(&b.0));
        assert_eq!(
            got,
            [
                ("eval/10deg5cm".to_string(), 50.0),
                ("eval/rot_deg".to_string(), 12.25),
                ("eval_per_class/mug/objects".to_string(), 3.0),
                ("eval_per_class/mug/rot_deg".to_string(), 20.5),
                ("objective".to_string(), 1.5),
            ]
        );
        assert_eq!(events[2].0, Some(301));
        assert_eq!(events[2].1, [("lr_heads".to_string(), 5e-4f32)]);
    }
}
