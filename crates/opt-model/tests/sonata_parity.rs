//! Sonata against the reference (`fixtures/sonata-*/`, README there): the transform, the
//! serialization of every stage, the windows, every block's intermediates, pooling, the up-cast
//! and both point lookups. Floats within the fixture's tolerance, integers exactly. Every case
//! folder `sonata-*` with an `io.safetensors` runs, each sized by its own `config.json`.

use std::path::Path;

use burn::tensor::Tensor;
use opt_fixtures::{TensorFile, assert_close, json, values};
use opt_model::checkpoint::LoadMode;
use opt_model::sonata::{
    FrameCloud, GridSampled, OrderShuffle, PointLookup, SerializationOrder, Sonata, SonataConfig,
    VoxelPick,
};

fn usizes(v: &serde_json::Value, key: &str) -> Vec<usize> {
    v[key]
        .as_array()
        .unwrap_or_else(|| panic!("config.json model.{key} is not a list"))
        .iter()
        .map(|x| x.as_u64().expect("an integer") as usize)
        .collect()
}

/// The encoder the fixture's `config.json` describes; refuses options this port does not have.
fn config_of(meta: &serde_json::Value, grid_size: f64) -> SonataConfig {
    let m = &meta["model"];
    for (key, want) in [
        ("pre_norm", serde_json::json!(true)),
        ("enable_rpe", serde_json::json!(false)),
        ("enc_mode", serde_json::json!(true)),
        ("layer_scale", serde_json::Value::Null),
        ("qk_scale", serde_json::Value::Null),
    ] {
        assert_eq!(m[key], want, "config.json model.{key}: unsupported value");
    }
    let order: Vec<SerializationOrder> = m["order"]
        .as_array()
        .expect("model.order")
        .iter()
        .map(|o| o.as_str().expect("an order name").parse().unwrap())
        .collect();
    SonataConfig::new(
        order,
        usizes(m, "stride"),
        usizes(m, "enc_depths"),
        usizes(m, "enc_channels"),
        usizes(m, "enc_num_head"),
        usizes(m, "enc_patch_size"),
    )
    .with_in_channels(m["in_channels"].as_u64().unwrap() as usize)
    .with_mlp_ratio(m["mlp_ratio"].as_f64().unwrap())
    .with_qkv_bias(m["qkv_bias"].as_bool().unwrap())
    .with_mask_token(m["mask_token"].as_bool().unwrap())
    .with_grid_size(grid_size)
}

fn rows3(v: &[f32]) -> Vec<[f32; 3]> {
    v.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect()
}

fn flat3<T: Copy>(v: &[[T; 3]]) -> Vec<T> {
    v.iter().flatten().copied().collect()
}

fn as_i64(v: &[usize]) -> Vec<i64> {
    v.iter().map(|&x| x as i64).collect()
}

struct Check<'a> {
    io: &'a TensorFile,
    case: String,
    atol: f32,
    rtol: f32,
    checked: std::collections::BTreeSet<String>,
}

impl Check<'_> {
    fn ints(&mut self, key: &str, got: &[i64]) {
        assert_eq!(got, self.io.i64(key).as_slice(), "{}: {key}", self.case);
        self.checked.insert(key.to_string());
    }

    fn floats(&mut self, key: &str, got: &[f32]) {
        let want = self.io.f32(key);
        assert_close(
            &format!("{}: {key}", self.case),
            got,
            &want,
            self.atol,
            self.rtol,
        );
        self.checked.insert(key.to_string());
    }

    fn tensor(&mut self, key: &str, got: &Tensor<2>) {
        assert_eq!(
            got.dims().to_vec(),
            self.io.shape(key),
            "{}: {key} shape",
            self.case
        );
        self.floats(key, &values(got.clone()));
    }
}

fn check_transform(c: &mut Check<'_>, s: &GridSampled) {
    c.floats("transform.shift", &flat3(&s.shift));
    c.floats("transform.centered_coord", &flat3(&s.centered));
    c.ints("transform.grid_coord_point", &flat3(&s.grid_coord_point));
    c.ints("transform.grid_min", &flat3(&s.grid_min));
    c.ints(
        "transform.fnv_hash_u64_as_i64",
        &s.hash.iter().map(|&h| h as i64).collect::<Vec<_>>(),
    );
    c.ints("transform.inverse_local", &as_i64(&s.inverse_local));
    c.ints("transform.inverse_global", &as_i64(&s.inverse_global));
    c.floats("point.coord", &flat3(&s.coord));
    c.floats("point.color", &flat3(&s.color));
    c.floats("point.feat", &s.features());
    c.ints("point.grid_coord", &flat3(&s.grid_coord));
    c.ints("point.offset", &as_i64(&s.offsets));
    c.ints("point.batch", &as_i64(&s.batch));
}

fn run_case(dir: &Path) {
    let case = dir.file_name().unwrap().to_string_lossy().to_string();
    let meta = json(&dir.join("config.json"));
    let io = TensorFile::open(&dir.join("io.safetensors"));
    let device = opt_fixtures::device();
    let config = config_of(&meta, io.f64("input.grid_size")[0]);
    let mut model: Sonata = config.init(&device);
    let report = model
        .load_reference(&dir.join("weights.safetensors"), LoadMode::Strict)
        .unwrap_or_else(|e| panic!("{case}: {e}"));
    assert!(report.applied > 0);

    let coord = rows3(&io.f32("input.coord"));
    let color = rows3(&io.f32("input.color"));
    let normal = rows3(&io.f32("input.normal"));
    let mut frames = Vec::new();
    let mut start = 0;
    for end in io.i64("input.point_offset") {
        let end = end as usize;
        frames.push(FrameCloud {
            coord: coord[start..end].to_vec(),
            color: color[start..end].to_vec(),
            normal: normal[start..end].to_vec(),
        });
        start = end;
    }
    let picks: Vec<usize> = io
        .i64("transform.select_index_local")
        .iter()
        .map(|&i| i as usize)
        .collect();
    let perms: Vec<Vec<usize>> = (0..config.stages())
        .map(|s| {
            io.i64(&format!("stage{s}.order_perm"))
                .iter()
                .map(|&i| i as usize)
                .collect()
        })
        .collect();
    let out = model
        .forward(
            &frames,
            VoxelPick::Given(&picks),
            OrderShuffle::Given(&perms),
            true,
        )
        .unwrap_or_else(|e| panic!("{case}: {e}"));

    let tol = &meta["tolerance"];
    let mut c = Check {
        io: &io,
        case: case.clone(),
        atol: tol["atol"].as_f64().unwrap() as f32,
        rtol: tol["rtol"].as_f64().unwrap() as f32,
        checked: Default::default(),
    };
    check_transform(&mut c, &out.sampled);
    c.tensor("embedding.out", &out.embedding);
    for (s, stage) in out.stages.iter().enumerate() {
        let l = &stage.layout;
        let key = |k: &str| format!("stage{s}.{k}");
        c.ints(&key("serialized_depth"), &[l.serialization.depth as i64]);
        for (o, order) in config.order.iter().enumerate() {
            c.ints(&key(&format!("code.{order}")), &l.serialization.codes[o]);
        }
        c.ints(
            &key("serialized_code"),
            &l.serialization.serialized_code.concat(),
        );
        c.ints(
            &key("serialized_order"),
            &as_i64(&l.serialization.serialized_order.concat()),
        );
        c.ints(
            &key("serialized_inverse"),
            &as_i64(&l.serialization.serialized_inverse.concat()),
        );
        c.ints(&key("patch_size_effective"), &[l.patch_size as i64]);
        c.ints(&key("pad"), &as_i64(&l.pad));
        c.ints(&key("unpad"), &as_i64(&l.unpad));
        c.ints(&key("cu_seqlens"), &as_i64(&l.cu_seqlens));
        c.ints(&key("grid_coord"), &flat3(&l.grid_coord));
        c.floats(&key("coord"), &flat3(&l.coord));
        c.ints(&key("batch"), &as_i64(&l.batch));
        c.ints(&key("offset"), &as_i64(&l.offsets));
        if s > 0 {
            c.ints(
                &key("pool.pooling_inverse"),
                &as_i64(l.pooling_inverse.as_ref().unwrap()),
            );
            let (reduced, pooled) = stage.pooled.as_ref().expect("recorded pooling");
            c.tensor(&key("pool.reduced"), reduced);
            c.tensor(&key("pool.out"), pooled);
        }
        assert_eq!(stage.blocks.len(), config.enc_depths[s]);
        for (i, b) in stage.blocks.iter().enumerate() {
            let bk = |k: &str| key(&format!("block{i}.{k}"));
            c.tensor(&bk("in"), &b.input);
            c.tensor(&bk("cpe_out"), &b.cpe_out);
            c.tensor(&bk("after_cpe"), &b.after_cpe);
            c.tensor(&bk("attn_out"), &b.attn_out);
            c.tensor(&bk("after_attn"), &b.after_attn);
            c.tensor(&bk("mlp_out"), &b.mlp_out);
            c.tensor(&bk("out"), &b.out);
        }
        c.tensor(&key("out"), &stage.out);
    }
    assert_eq!(
        out.voxel_features.dims()[1],
        meta["out_channels_upcast"].as_u64().unwrap() as usize
    );
    c.tensor("upcast.voxel", &out.voxel_features);
    c.tensor(
        "upcast.point_optpose",
        &out.point_features(PointLookup::Reference),
    );
    c.tensor(
        "upcast.point_global_inverse",
        &out.point_features(PointLookup::PerFrame),
    );
    // Every stored tensor is either an input or checked.
    let unchecked: Vec<&String> = io
        .tensors
        .keys()
        .filter(|k| {
            !k.starts_with("input.")
                && *k != "transform.select_index_local"
                && !k.ends_with(".order_perm")
                && !c.checked.contains(*k)
        })
        .collect();
    assert!(unchecked.is_empty(), "{case}: not compared: {unchecked:?}");
    println!("{case}: {} tensors match", c.checked.len());
}

#[test]
fn sonata_matches_the_reference_fixtures() {
    for dir in opt_fixtures::case_folders("sonata-") {
        run_case(&dir);
    }
}
