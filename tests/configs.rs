//! Every shipped configuration loads, validates and describes a buildable model.

#[test]
fn every_shipped_config_is_valid() {
    let mut names = Vec::new();
    for entry in std::fs::read_dir("configs").unwrap() {
        let path = entry.unwrap().path();
        if path.extension().and_then(|e| e.to_str()) != Some("toml") {
            continue;
        }
        let config = opt_train::TrainConfig::from_file(&path, &[])
            .unwrap_or_else(|e| panic!("{}: {e}", path.display()));
        let model =
            opt_train::model_config(&config).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
        for clip in &config.optim.clip {
            regex::Regex::new(&clip.pattern).unwrap();
        }
        if config.model.preset == opt_train::config::ModelPreset::Paper {
            assert_eq!(model.num_keypoints, 128, "{}", path.display());
            assert_eq!(config.data.points, 1024, "{}", path.display());
            assert_eq!(config.data.image_size, 518, "{}", path.display());
        }
        names.push(path.file_stem().unwrap().to_str().unwrap().to_string());
    }
    names.sort();
    assert_eq!(
        names,
        [
            "finetune",
            "housecat6d",
            "nocs-real275",
            "omni6dpose",
            "pretrain-geometry",
            "quickstart",
            "quickstart-object"
        ]
    );
}

#[test]
fn every_shipped_backbone_size_is_valid() {
    let mut names = Vec::new();
    for entry in std::fs::read_dir("configs/models").unwrap() {
        let path = entry.unwrap().path();
        let vggt = opt_model::vggt::VggtConfig::from_toml_file(&path)
            .unwrap_or_else(|e| panic!("{}: {e}", path.display()));
        assert!(
            vggt.dpt_layer_idx.iter().all(|&i| i < vggt.depth),
            "{}",
            path.display()
        );
        names.push(path.file_stem().unwrap().to_str().unwrap().to_string());
    }
    names.sort();
    assert_eq!(names, ["vggt-1b", "vggt-small"]);
}
