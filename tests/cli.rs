//! The integration tests: the real `ctdg-infer` binary on real files (the shipped Acrobot
//! model and demo dataset, datasets written here straight from the contract with the mcap
//! crate, and deliberately broken files).
use std::{
    collections::BTreeMap,
    fs,
    path::{Path, PathBuf},
    process::{Command, Output},
};

use ctdg_infer::proto;
use prost::Message as _;

const MODEL: &str = "models/acrobot/s-ctdg.onnx";
const DEMO: &str = "models/acrobot/demo.mcap";

fn repo(path: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join(path)
}

/// Runs the binary with `args`.
fn ctdg(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_ctdg-infer")).args(args).output().expect("the binary runs")
}

fn text(bytes: &[u8]) -> String {
    String::from_utf8_lossy(bytes).into_owned()
}

/// Runs `augment` and asserts success; returns stdout.
fn augment_ok(args: &[&str]) -> String {
    let out = ctdg(&[&["augment"], args].concat());
    assert!(out.status.success(), "augment {args:?} failed:\n{}", text(&out.stderr));
    text(&out.stdout)
}

/// Runs a command that must fail: non-zero exit, `needle` in stderr, and no file of any kind
/// (output or partial) left in `dir`.
fn refused(args: &[&str], needle: &str, dir: &Path) {
    let before: Vec<_> = listing(dir);
    let out = ctdg(args);
    let stderr = text(&out.stderr);
    assert!(!out.status.success(), "{args:?} succeeded; stderr:\n{stderr}");
    assert!(stderr.contains(needle), "{args:?}: expected `{needle}` in:\n{stderr}");
    assert_eq!(listing(dir), before, "{args:?} left files behind");
}

fn listing(dir: &Path) -> Vec<PathBuf> {
    let mut names: Vec<_> = fs::read_dir(dir).unwrap().map(|e| e.unwrap().path()).collect();
    names.sort();
    names
}

/// One message as read back by the mcap crate's own reader.
#[derive(Debug, Clone, PartialEq)]
struct Msg {
    topic: String,
    sequence: u32,
    log_time: u64,
    publish_time: u64,
    data: Vec<u8>,
}

fn messages(path: &Path) -> Vec<Msg> {
    let bytes = fs::read(path).unwrap();
    mcap::MessageStream::new(&bytes)
        .unwrap()
        .map(|m| {
            let m = m.unwrap();
            Msg {
                topic: m.channel.topic.clone(),
                sequence: m.sequence,
                log_time: m.log_time,
                publish_time: m.publish_time,
                data: m.data.into_owned(),
            }
        })
        .collect()
}

fn metadata(path: &Path, name: &str) -> Option<BTreeMap<String, String>> {
    let bytes = fs::read(path).unwrap();
    let summary = mcap::Summary::read(&bytes).unwrap().expect("a summary");
    summary
        .metadata_indexes
        .iter()
        .find(|i| i.name == name)
        .map(|i| mcap::read::metadata(&bytes, i).unwrap().metadata)
}

fn transitions(msgs: &[Msg], topic: &str) -> Vec<proto::Transition> {
    msgs.iter().filter(|m| m.topic == topic).map(|m| proto::Transition::decode(m.data.as_slice()).unwrap()).collect()
}

/// Where ONNX Runtime tests stand: they run wherever the library is found, and the test
/// command sets CTDG_REQUIRE_ORT=1 so that CI cannot skip them silently. A run without the
/// library fails saying so, or (`auto`) goes on without it and says so in its reason.
fn ort_or_skip(out: &Output) -> bool {
    let stderr = text(&out.stderr);
    if stderr.contains("no usable ONNX Runtime library") {
        assert!(std::env::var_os("CTDG_REQUIRE_ORT").is_none(), "ONNX Runtime required but not found:\n{stderr}");
        eprintln!("skipped: no ONNX Runtime library here");
        return false;
    }
    assert!(out.status.success(), "{stderr}");
    true
}

/// The invariants of any augmented file: every input message kept byte for byte, the right
/// number of counterfactuals, each from another action, carrying its source's fields.
fn check_augmented(input: &Path, output: &Path, factor: u64) -> Vec<proto::Transition> {
    let (before, after) = (messages(input), messages(output));
    let kept: Vec<&Msg> = after.iter().filter(|m| m.topic != "/ctdg/counterfactuals").collect();
    assert_eq!(kept.len(), before.len(), "input messages lost or added");
    for (a, b) in before.iter().zip(&kept) {
        assert_eq!(a, *b, "an input message changed");
    }
    let observed = transitions(&before, "/ctdg/transitions");
    let generated = transitions(&after, "/ctdg/counterfactuals");
    assert_eq!(generated.len() as u64, observed.len() as u64 * (factor - 1));
    let by_index: BTreeMap<u64, &proto::Transition> = observed.iter().map(|t| (t.index, t)).collect();
    for (i, cf) in generated.iter().enumerate() {
        assert_eq!(cf.index, i as u64, "counterfactual indices are dense from 0");
        assert_eq!(cf.origin, proto::Origin::Counterfactual as i32);
        let source = by_index[&cf.source_index];
        assert_ne!(cf.discrete_action, source.discrete_action, "a counterfactual repeats the observed action");
        assert!(cf.discrete_action < 3);
        assert_eq!((cf.episode, cf.step, &cf.state), (source.episode, source.step, &source.state));
        assert_eq!(cf.next_frame.len(), 6);
        assert!(cf.next_frame.iter().chain([&cf.reward]).all(|v| v.is_finite()));
        assert!(!cf.generator.is_empty());
    }
    assert_eq!(metadata(output, "ctdg.dataset"), metadata(input, "ctdg.dataset"));
    let record = metadata(output, "ctdg.augmentation").expect("ctdg.augmentation written");
    assert_eq!(record["factor"], factor.to_string());
    assert_eq!(record["counterfactuals"], generated.len().to_string());
    generated
}

#[test]
fn augments_the_demo_with_tract() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("aug.mcap");
    let stdout = augment_ok(&[MODEL, DEMO, "-o", out.to_str().unwrap(), "--backend", "tract"]);
    assert!(stdout.contains("backend tract") && stdout.contains("transitions/s"), "{stdout}");
    let generated = check_augmented(&repo(DEMO), &out, 4);
    assert_eq!(generated.len(), 6000);
    // Actions are spread over both other actions.
    let switched = generated.iter().filter(|t| t.discrete_action == 2).count();
    assert!(switched > generated.len() / 5 && switched < generated.len() * 3 / 5, "{switched}");
    assert_eq!(listing(dir.path()), vec![out], "a temporary file was left");
}

/// The model rows of `augment`'s summary line.
fn model_rows(stdout: &str) -> u64 {
    let before = stdout.split(" model rows)").next().expect("a summary line naming the model rows");
    before.rsplit(' ').next().unwrap().parse().unwrap()
}

/// Counterfactuals by (source, action), in file order.
fn by_source_and_action(generated: &[proto::Transition]) -> BTreeMap<(u64, u32), Vec<&proto::Transition>> {
    let mut groups: BTreeMap<(u64, u32), Vec<&proto::Transition>> = BTreeMap::new();
    for cf in generated {
        groups.entry((cf.source_index, cf.discrete_action)).or_default().push(cf);
    }
    groups
}

#[test]
fn counterfactuals_that_drew_the_same_action_share_a_row_unless_the_model_draws_at_random() {
    use ctdg_infer::{backend, model, onnx};
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("aug.mcap");
    // Batches of 500 rows, so that some transitions' counterfactuals are split between batches.
    let stdout = augment_ok(&[MODEL, DEMO, "-o", out.to_str().unwrap(), "--backend", "tract", "--batch", "500"]);
    let generated = check_augmented(&repo(DEMO), &out, 4);
    let groups = by_source_and_action(&generated);
    for same in groups.values() {
        assert!(same.iter().all(|cf| (&cf.next_frame, cf.reward) == (&same[0].next_frame, same[0].reward)), "{same:?}");
    }
    // 3 draws among 2 other actions: 1.75 distinct per transition on average, 3500 of 6000.
    let rows = model_rows(&stdout);
    assert!((groups.len() as u64..4000).contains(&rows), "{rows} model rows for {} distinct (source, action)", groups.len());
    assert!((3300..3700).contains(&groups.len()), "{} distinct (source, action)", groups.len());
    // The shared outcome is the model's on that row alone: each distinct row once, in one batch.
    let observed: BTreeMap<u64, proto::Transition> =
        transitions(&messages(&repo(DEMO)), "/ctdg/transitions").into_iter().map(|t| (t.index, t)).collect();
    let info = onnx::ModelInfo::read(&repo(MODEL)).unwrap();
    let spec = info.spec().unwrap();
    let engine = backend::open(backend::BackendChoice::Tract, &info, &Default::default()).unwrap().engine;
    let mut model = model::CounterfactualModel::new(info, spec, engine).unwrap();
    let mut batch = model.batch();
    let one_hot = |k: u32| (0..3).map(|i| if i == k { 1.0 } else { 0.0 }).collect::<Vec<f32>>();
    for &(source, action) in groups.keys() {
        let t = &observed[&source];
        batch.push(&t.state, &t.next_frame, &one_hot(t.discrete_action), &one_hot(action));
    }
    let prediction = model.predict(&batch).unwrap();
    for (row, same) in groups.values().enumerate() {
        let want = prediction.cf_next_state[row * 6..(row + 1) * 6].iter().chain([&prediction.cf_reward[row]]);
        for (got, want) in same[0].next_frame.iter().chain([&same[0].reward]).zip(want) {
            assert!((got - want).abs() <= 1e-5 * (1.0 + want.abs()), "{got} vs {want} alone");
        }
    }
    // A model that draws its noise in the graph: a row each, and repeated draws differ.
    let inspected = text(&ctdg(&["inspect", "tests/data/noisy-model.onnx"]).stdout);
    assert!(inspected.contains("not a function of its inputs alone: `u` (RandomNormalLike)"), "{inspected}");
    assert!(!text(&ctdg(&["inspect", MODEL]).stdout).contains("not a function"));
    let noisy = dir.path().join("noisy.mcap");
    let out = ctdg(&["augment", "tests/data/noisy-model.onnx", DEMO, "-o", noisy.to_str().unwrap(), "--backend", "ort-cpu"]);
    if !ort_or_skip(&out) {
        return;
    }
    assert_eq!(model_rows(&text(&out.stdout)), 6000);
    let generated = transitions(&messages(&noisy), "/ctdg/counterfactuals");
    let repeated: Vec<_> = by_source_and_action(&generated).into_values().filter(|same| same.len() > 1).collect();
    assert!(repeated.len() > 1000, "{} repeated draws", repeated.len());
    for same in repeated {
        assert_ne!(same[0].next_frame, same[1].next_frame, "two draws of the noise gave one outcome");
    }
}

#[test]
fn ort_and_tract_agree() {
    let dir = tempfile::tempdir().unwrap();
    let (a, b) = (dir.path().join("tract.mcap"), dir.path().join("ort.mcap"));
    augment_ok(&[MODEL, DEMO, "-o", a.to_str().unwrap(), "--backend", "tract", "--factor", "3"]);
    let out = ctdg(&["augment", MODEL, DEMO, "-o", b.to_str().unwrap(), "--backend", "ort-cpu", "--factor", "3"]);
    if !ort_or_skip(&out) {
        return;
    }
    assert!(text(&out.stdout).contains("backend ort-cpu"), "{}", text(&out.stdout));
    let generated = check_augmented(&repo(DEMO), &b, 3);
    let reference = transitions(&messages(&a), "/ctdg/counterfactuals");
    for (x, y) in generated.iter().zip(&reference) {
        assert_eq!((x.source_index, x.discrete_action), (y.source_index, y.discrete_action));
        for (p, q) in x.next_frame.iter().chain([&x.reward]).zip(y.next_frame.iter().chain([&y.reward])) {
            assert!((p - q).abs() <= 1e-4 * (1.0 + q.abs()), "ort {p} vs tract {q}");
        }
    }
}

#[test]
fn output_does_not_depend_on_batch_size_or_but_does_on_seed() {
    let dir = tempfile::tempdir().unwrap();
    let run = |name: &str, batch: &str, seed: &str| {
        let path = dir.path().join(name);
        augment_ok(&[MODEL, DEMO, "-o", path.to_str().unwrap(), "--backend", "tract", "--batch", batch, "--seed", seed]);
        transitions(&messages(&path), "/ctdg/counterfactuals")
    };
    let (big, small, odd) = (run("a.mcap", "4096", "5"), run("b.mcap", "7", "5"), run("c.mcap", "1000", "5"));
    let actions = |ts: &[proto::Transition]| ts.iter().map(|t| t.discrete_action).collect::<Vec<_>>();
    assert_eq!(actions(&big), actions(&small));
    assert_eq!(actions(&big), actions(&odd));
    for (x, y) in big.iter().zip(&small).chain(big.iter().zip(&odd)) {
        for (p, q) in x.next_frame.iter().chain([&x.reward]).zip(y.next_frame.iter().chain([&y.reward])) {
            assert!((p - q).abs() <= 1e-5 * (1.0 + q.abs()), "{p} vs {q} across batch sizes");
        }
    }
    assert_ne!(actions(&big), actions(&run("d.mcap", "4096", "6")), "the seed changes the draws");
}

/// A golden file from `python -m ctdg_train export --golden`: inputs and torch's outputs.
#[derive(serde::Deserialize)]
struct Golden {
    inputs: BTreeMap<String, GoldenTensor>,
    outputs: BTreeMap<String, GoldenTensor>,
}

#[derive(serde::Deserialize)]
struct GoldenTensor {
    shape: Vec<usize>,
    data: Vec<f32>,
}

/// Every shipped counterfactual model: (model, golden file), S-CTDG and WRe-CTDG per env and
/// both image models of Acrobot.
fn shipped_counterfactual_models() -> Vec<(PathBuf, PathBuf)> {
    let mut found = Vec::new();
    for env in ["acrobot", "halfcheetah", "ant", "diabetes"] {
        for framework in ["s-ctdg", "wre-ctdg"] {
            let dir = repo("models").join(env);
            found.push((dir.join(format!("{framework}.onnx")), dir.join(format!("{framework}.golden.json"))));
        }
    }
    for framework in ["s-ctdg-image", "wre-ctdg-image"] {
        found.push((repo(&format!("models/acrobot/{framework}.onnx")), repo(&format!("models/acrobot/{framework}.golden.json"))));
    }
    found
}

#[test]
fn every_backend_matches_torch_on_every_shipped_model() {
    use ctdg_infer::backend::{self, BackendChoice, BackendOptions, Input};
    for (model, golden) in shipped_counterfactual_models() {
        let golden: Golden = serde_json::from_str(&fs::read_to_string(&golden).unwrap()).unwrap();
        let info = ctdg_infer::onnx::ModelInfo::read(&model).unwrap();
        let name = model.strip_prefix(repo("models")).unwrap().display().to_string();
        // Relative tolerances: 1e-4 on the CPU; 1e-3 on CUDA, whose matrix products may use TF32.
        // Every shipped numeric counterfactual model is a graph of dense layers; the image
        // model's convolutions are not, and the dense engines must say so.
        let mut choices = vec![(BackendChoice::Tract, 1e-4)];
        match backend::open(BackendChoice::Dense, &info, &BackendOptions::default()) {
            Ok(_) if info.get("ctdg.state_kind") == Some("image") => panic!("{name}: the dense engine took convolutions"),
            Err(e) if info.get("ctdg.state_kind") == Some("image") => assert!(e.to_string().contains("not a dense graph"), "{name}: {e}"),
            _ => choices.push((BackendChoice::Dense, 1e-4)),
        }
        let ort_missing = backend::open(BackendChoice::OrtCpu, &info, &BackendOptions::default()).is_err();
        if ort_missing {
            assert!(std::env::var_os("CTDG_REQUIRE_ORT").is_none(), "ONNX Runtime required but not found");
        } else {
            choices.push((BackendChoice::OrtCpu, 1e-4));
        }
        if backend::open(BackendChoice::OrtCuda, &info, &BackendOptions::default()).is_ok() {
            choices.push((BackendChoice::OrtCuda, 1e-3));
        }
        for (choice, tolerance) in choices {
            let mut engine = backend::open(choice, &info, &BackendOptions::default()).unwrap().engine;
            let inputs: Vec<Input> = golden
                .inputs
                .iter()
                .map(|(name, t)| Input { name, shape: &t.shape, data: &t.data })
                .collect();
            let mut outputs: Vec<_> = golden.outputs.keys().map(|n| backend::Output::named(n)).collect();
            engine.run(&inputs, &mut outputs).unwrap();
            for output in &outputs {
                let want = &golden.outputs[&output.name];
                assert_eq!(output.shape, want.shape, "{name} {choice}: {}", output.name);
                for (got, want) in output.data.iter().zip(&want.data) {
                    assert!(
                        (got - want).abs() <= tolerance * (1.0 + want.abs()),
                        "{name} {choice} {}: {got} vs torch {want}",
                        output.name
                    );
                }
            }
        }
    }
}

/// The spec of a dataset written here: an env's states and actions (contract §1.1).
struct Layout {
    env: &'static str,
    state_dim: usize,
    stack_len: usize,
    /// Discrete actions: how many; 0 for a box of `box_dim` values in [-1, 1].
    actions: u32,
    box_dim: usize,
}

const ACROBOT: Layout = Layout { env: "Acrobot-v1", state_dim: 6, stack_len: 2, actions: 3, box_dim: 0 };
const HALFCHEETAH: Layout = Layout { env: "HalfCheetah-v5", state_dim: 17, stack_len: 4, actions: 0, box_dim: 6 };

/// An Acrobot dataset written by [`write_dataset`] with lz4 chunks.
fn write_contract_dataset(path: &Path, n: u64, value: impl Fn(u64) -> f32, with_record: bool) {
    write_dataset(path, &ACROBOT, n, value, with_record, Some(mcap::Compression::Lz4));
}

/// A dataset written from the contract alone with the mcap crate: chunks of a few KiB, the
/// `ctdg.dataset` record after the messages, a foreign channel, an attachment.
fn write_dataset(
    path: &Path,
    layout: &Layout,
    n: u64,
    value: impl Fn(u64) -> f32,
    with_record: bool,
    compression: Option<mcap::Compression>,
) {
    let file = std::io::BufWriter::new(fs::File::create(path).unwrap());
    let mut w = mcap::WriteOptions::new()
        .compression(compression)
        .chunk_size(Some(4096))
        .profile("ros2")
        .create(file)
        .unwrap();
    let channel = transitions_channel(&mut w);
    let json = w.add_schema("Note", "jsonschema", br#"{"type":"object"}"#).unwrap();
    let notes = w.add_channel(json, "/notes", "json", &BTreeMap::new()).unwrap();
    for i in 0..n {
        write_transition(&mut w, channel, &contract_transition(layout, i, &value));
        if i % 10 == 0 {
            let note = mcap::records::MessageHeader { channel_id: notes, sequence: i as u32, log_time: i * 200_000_000, publish_time: 0 };
            w.write_to_known_channel(&note, format!("{{\"i\":{i}}}").as_bytes()).unwrap();
        }
    }
    w.attach(&mcap::Attachment {
        log_time: 1,
        create_time: 2,
        name: "calibration.yaml".into(),
        media_type: "text/yaml".into(),
        data: b"k: 1\n".as_slice().into(),
    })
    .unwrap();
    if with_record {
        w.write_metadata(&dataset_record(layout)).unwrap();
    }
    w.write_metadata(&mcap::records::Metadata { name: "operator".into(), metadata: [("name".into(), "x".into())].into() })
        .unwrap();
    w.finish().unwrap();
}

/// The `ctdg.dataset` record of a numeric dataset of `layout` (§1.1).
fn dataset_record(layout: &Layout) -> mcap::records::Metadata {
    let (state_dim, stack_len) = (layout.state_dim.to_string(), layout.stack_len.to_string());
    let action_space = match layout.actions {
        0 => format!("box:{}:-1:1", layout.box_dim),
        n => format!("discrete:{n}"),
    };
    let record = [
        ("format_version", "1"),
        ("env", layout.env),
        ("state_kind", "numeric"),
        ("state_dim", &state_dim),
        ("stack_len", &stack_len),
        ("action_space", &action_space),
        ("noise", "observation:normal:0.01:1.0"),
        ("dt", "0.2"),
    ];
    let metadata = record.iter().map(|(k, v)| (k.to_string(), v.to_string())).collect();
    mcap::records::Metadata { name: "ctdg.dataset".into(), metadata }
}

/// Observed transition `i` of a dataset of `layout`, its states scaled by `value`.
fn contract_transition(layout: &Layout, i: u64, value: &impl Fn(u64) -> f32) -> proto::Transition {
    let (d, frames) = (layout.state_dim, layout.stack_len * layout.state_dim);
    proto::Transition {
        index: i,
        episode: i / 50,
        step: (i % 50) as u32,
        state: (0..frames).map(|k| value(i) * ((k as f32 + 1.0) / frames as f32)).collect(),
        next_frame: (0..d).map(|k| value(i + 1) * ((k as f32 + 1.0) / d as f32)).collect(),
        discrete_action: (i % u64::from(layout.actions.max(1))) as u32,
        action: (0..layout.box_dim).map(|k| ((i + k as u64) as f32 * 0.37).sin()).collect(),
        reward: -1.0,
        ..Default::default()
    }
}

/// Writes `t` on `channel` at the time of its step (`dt` 0.2 s).
fn write_transition<W: std::io::Write + std::io::Seek>(w: &mut mcap::Writer<W>, channel: u16, t: &proto::Transition) {
    let header = mcap::records::MessageHeader {
        channel_id: channel,
        sequence: t.index as u32,
        log_time: t.index * 200_000_000,
        publish_time: t.index * 200_000_000 + 1,
    };
    w.write_to_known_channel(&header, &t.encode_to_vec()).unwrap();
}

type FileWriter = mcap::Writer<std::io::BufWriter<fs::File>>;

/// An Acrobot dataset of the transitions `indices`, in that order, in zstd chunks of a few KiB,
/// on the channel that `lay_out` returns: it adds that channel to the writer, and whatever else
/// a case needs.
fn write_laid_out(path: &Path, indices: impl IntoIterator<Item = u64>, lay_out: impl FnOnce(&mut FileWriter) -> u16) {
    write_recorded(path, indices, lay_out, |_| {});
}

/// As [`write_laid_out`], its `ctdg.dataset` record changed by `edit`.
fn write_recorded(
    path: &Path,
    indices: impl IntoIterator<Item = u64>,
    lay_out: impl FnOnce(&mut FileWriter) -> u16,
    edit: impl FnOnce(&mut BTreeMap<String, String>),
) {
    let file = std::io::BufWriter::new(fs::File::create(path).unwrap());
    let mut w = mcap::WriteOptions::new().compression(Some(mcap::Compression::Zstd)).chunk_size(Some(4096)).create(file).unwrap();
    let channel = lay_out(&mut w);
    for i in indices {
        write_transition(&mut w, channel, &contract_transition(&ACROBOT, i, &|i| (i as f32 * 0.1).sin()));
    }
    let mut record = dataset_record(&ACROBOT);
    edit(&mut record.metadata);
    w.write_metadata(&record).unwrap();
    w.finish().unwrap();
}

/// An Acrobot dataset of `n` transitions in order, each changed by `edit` (its index, it).
fn write_edited(path: &Path, n: u64, edit: impl Fn(u64, &mut proto::Transition)) {
    write_laid_out(path, [], |w| {
        let channel = transitions_channel(w);
        for i in 0..n {
            let mut t = contract_transition(&ACROBOT, i, &|i| (i as f32 * 0.1).sin());
            edit(i, &mut t);
            write_transition(w, channel, &t);
        }
        channel
    });
}

/// The contract's transition schema, at an id of its own.
fn transitions_schema(w: &mut FileWriter) -> u16 {
    w.add_schema("ctdg.Transition", "protobuf", ctdg_infer::dataset::TRANSITION_DESCRIPTORS).unwrap()
}

/// The contract's transitions channel, on a schema of its own.
fn transitions_channel(w: &mut FileWriter) -> u16 {
    let schema = transitions_schema(w);
    w.add_channel(schema, "/ctdg/transitions", "protobuf", &BTreeMap::new()).unwrap()
}

#[test]
fn the_transitions_schema_is_the_one_its_channel_names() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("out.mcap");
    let json = |w: &mut FileWriter| w.add_schema("ctdg.Transition", "jsonschema", br#"{"type":"object"}"#).unwrap();
    // A JSON schema of the same name at another id, before the channel's or after it.
    let valid = dir.path().join("valid.mcap");
    write_laid_out(&valid, 0..40, |w| {
        json(w);
        transitions_channel(w)
    });
    augment_ok(&[MODEL, valid.to_str().unwrap(), "-o", out.to_str().unwrap(), "--backend", "tract", "--factor", "2"]);
    check_augmented(&valid, &out, 2);
    fs::remove_file(&out).unwrap();
    let on_json = dir.path().join("on-json.mcap");
    write_laid_out(&on_json, 0..40, |w| {
        transitions_schema(w);
        let schema = json(w);
        w.add_channel(schema, "/ctdg/transitions", "protobuf", &BTreeMap::new()).unwrap()
    });
    refused(
        &["augment", MODEL, on_json.to_str().unwrap(), "-o", out.to_str().unwrap(), "--backend", "tract"],
        "channel `/ctdg/transitions` has schema `ctdg.Transition` (jsonschema)",
        dir.path(),
    );
}

/// A schema or channel id given twice, to records of other contents: the mcap crate's writer
/// refuses to write that, so the file is written with a second id (`define`, given the first
/// schema and channel ids, returns the id to renumber, the id it becomes, and the bytes that
/// follow the id in its record), which is then renumbered in place (no chunks, no summary, no
/// data section CRC to keep true).
#[test]
fn a_schema_or_channel_id_given_to_two_different_records_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    type Define<'a> = &'a dyn Fn(&mut FileWriter, u16, u16) -> (u16, u16, Vec<u8>);
    let twice = |name: &str, define: Define| {
        let path = dir.path().join(name);
        let file = std::io::BufWriter::new(fs::File::create(&path).unwrap());
        let mut w = mcap::WriteOptions::new()
            .use_chunks(false)
            .emit_summary_records(false)
            .emit_summary_offsets(false)
            .calculate_data_section_crc(false)
            .create(file)
            .unwrap();
        let schema = transitions_schema(&mut w);
        let channel = w.add_channel(schema, "/ctdg/transitions", "protobuf", &BTreeMap::new()).unwrap();
        let (second, first, pattern) = define(&mut w, schema, channel);
        for i in 0..10 {
            write_transition(&mut w, channel, &contract_transition(&ACROBOT, i, &|i| (i as f32 * 0.1).sin()));
        }
        w.write_metadata(&dataset_record(&ACROBOT)).unwrap();
        w.finish().unwrap();
        drop(w);
        let mut bytes = fs::read(&path).unwrap();
        let start = [&second.to_le_bytes()[..], &pattern].concat();
        let at = bytes.windows(start.len()).position(|b| b == start).expect("the second record is in the file");
        bytes[at..at + 2].copy_from_slice(&first.to_le_bytes());
        fs::write(&path, bytes).unwrap();
        path
    };
    let schema = twice("schema.mcap", &|w, schema, _| {
        let id = w.add_schema("ctdg.Transition", "jsonschema", b"{}").unwrap();
        (id, schema, [&15u32.to_le_bytes()[..], b"ctdg.Transition"].concat())
    });
    let length = ctdg_infer::dataset::TRANSITION_DESCRIPTORS.len();
    let needle = format!(
        "two schema records of id 1 differ (`ctdg.Transition` protobuf, {length} bytes of data; `ctdg.Transition` jsonschema, 2 bytes): an id names one schema"
    );
    refused(&["inspect", schema.to_str().unwrap()], &needle, dir.path());
    let channel = twice("channel.mcap", &|w, schema, channel| {
        let id = w.add_channel(schema, "/other", "protobuf", &BTreeMap::new()).unwrap();
        (id, channel, [&schema.to_le_bytes()[..], &6u32.to_le_bytes(), b"/other"].concat())
    });
    let needle = "two channel records of id 1 differ (`/ctdg/transitions`, schema 1; `/other`, schema 1): an id names one channel";
    refused(&["inspect", channel.to_str().unwrap()], needle, dir.path());
}

/// What §1.1 and §1.2 ask of a dataset beyond its shape, refused as python_train's reader
/// refuses it (test_dataset.py::test_what_the_contract_asks_beyond_the_shape_is_refused_as_ctdg_infer_refuses_it):
/// every key of the record, `dt` in seconds, one shape key, observed experience on the
/// observed channel, and schema data that a generic decoder can read.
#[test]
fn a_dataset_breaking_the_contract_beyond_its_shape_is_refused_by_name() {
    let dir = tempfile::tempdir().unwrap();
    let schema_data = |path: &Path, data: &[u8]| {
        write_laid_out(path, 0..20, |w| {
            let schema = w.add_schema("ctdg.Transition", "protobuf", data).unwrap();
            w.add_channel(schema, "/ctdg/transitions", "protobuf", &BTreeMap::new()).unwrap()
        })
    };
    let unreadable = "the schema data of channel `/ctdg/transitions` is not a self-contained FileDescriptorSet \
                      defining `ctdg.Transition` (contract §1.2)";
    // Transitions 0..20, then `data` as one more message on `topic`.
    let one_more = |path: &Path, topic: &'static str, data: Vec<u8>| {
        write_laid_out(path, 0..20, |w| {
            let channel = transitions_channel(w);
            let on = match topic {
                "/ctdg/transitions" => channel,
                _ => w.add_channel(1, topic, "protobuf", &BTreeMap::new()).unwrap(),
            };
            let header = mcap::records::MessageHeader { channel_id: on, sequence: 0, log_time: 0, publish_time: 0 };
            w.write_to_known_channel(&header, &data).unwrap();
            channel
        })
    };
    let generated = proto::Transition { source_index: 0, ..contract_transition(&ACROBOT, 0, &|i| i as f32) };
    // A recorded outcome (§1.2, field 14) of the given new frame.
    let outcome = |next_frame: Vec<f32>| proto::Outcome { discrete_action: 2, next_frame, ..Default::default() };
    type Case<'a> = (&'a str, &'a dyn Fn(&Path), String);
    let cases: [Case; 12] = [
        ("no-dt", &|p| write_recorded(p, 0..20, transitions_channel, |r| drop(r.remove("dt"))), "has no `dt` (contract §1.1)".into()),
        (
            "no-env-noise",
            &|p| {
                write_recorded(p, 0..20, transitions_channel, |r| {
                    r.remove("env");
                    r.remove("noise");
                })
            },
            "has no `env`, `noise` (contract §1.1)".into(),
        ),
        (
            "dt-zero",
            &|p| write_recorded(p, 0..20, transitions_channel, |r| drop(r.insert("dt".into(), "0".into()))),
            "`dt` = `0` is not a positive number of seconds between steps".into(),
        ),
        (
            "both-shapes",
            &|p| write_recorded(p, 0..20, transitions_channel, |r| drop(r.insert("image_shape".into(), "3,64,64".into()))),
            "`image_shape` = `3,64,64` on numeric states, whose record has none".into(),
        ),
        (
            "counterfactual-origin",
            &|p| write_edited(p, 20, |i, t| t.origin = if i == 3 { proto::Origin::Counterfactual as i32 } else { 0 }),
            "observed transition 3: `origin` is COUNTERFACTUAL, on the channel of observed experience (§1.2)".into(),
        ),
        ("unknown-origin", &|p| write_edited(p, 20, |i, t| t.origin = if i == 4 { 7 } else { 0 }), "observed transition 4: `origin` is 7".into()),
        // As python_train's reader refuses them (test_dataset.py): a message that does not
        // decode, or whose `index` comes length-delimited; a counterfactual of the observed origin.
        (
            "garbage-transition",
            &|p| one_more(p, "/ctdg/transitions", b"\xff\xff\xff".to_vec()),
            "message 1 on `/ctdg/transitions` (in file order, from 1) is not a ctdg.Transition (".into(),
        ),
        (
            "wire-type",
            &|p| one_more(p, "/ctdg/transitions", b"\x0a\x01\x00".to_vec()),
            "is not a ctdg.Transition (failed to decode Protobuf message: Transition.index: invalid wire type".into(),
        ),
        (
            "observed-counterfactual",
            &|p| one_more(p, "/ctdg/counterfactuals", generated.encode_to_vec()),
            "counterfactual 0: `origin` is OBSERVED, on the channel of generated experience (§1.4)".into(),
        ),
        ("empty-schema", &|p| schema_data(p, b""), format!("{unreadable}: it is empty")),
        ("garbage-schema", &|p| schema_data(p, b"\xff\xff\xff"), format!("{unreadable}: it does not decode as one")),
        (
            "frame-schema",
            &|p| schema_data(p, ctdg_infer::frames::FRAME_DESCRIPTORS),
            format!("{unreadable}: none of its 2 file(s) defines `ctdg.Transition`"),
        ),
    ];
    // Held to the spec by the pass over the transitions (the spec is the record's, which a file
    // may hold last), so by the commands that read them, not by `inspect`'s check of the file.
    let in_the_pass: [Case; 3] = [
        (
            "frame-ids",
            &|p| write_edited(p, 20, |i, t| t.state_frames = if i == 4 { vec![1, 2] } else { vec![] }),
            "observed transition 4: `state_frames` names 2 frames; a numeric state has none".into(),
        ),
        (
            "mixed-noise",
            &|p| write_edited(p, 20, |i, t| t.noise = vec![0.1; if i == 6 { 2 } else { 4 }]),
            "observed transition 6: `noise` has 2 values, an earlier transition's 4; the noise is known for every \
             transition or for none (§1.2)"
                .into(),
        ),
        (
            "outcome-frame",
            &|p| write_edited(p, 20, |i, t| t.counterfactuals = vec![outcome(vec![0.0; if i == 9 { 5 } else { 6 }])]),
            "observed transition 9: its recorded counterfactual 0 (§1.2, field 14): `next_frame` has 5 floats, state_dim is 6"
                .into(),
        ),
    ];
    let out = dir.path().join("out.mcap");
    for ((name, write, needle), at_open) in cases.into_iter().map(|c| (c, true)).chain(in_the_pass.into_iter().map(|c| (c, false))) {
        let input = dir.path().join(format!("{name}.mcap"));
        write(&input);
        let input = input.to_str().unwrap();
        refused(&["augment", MODEL, input, "-o", out.to_str().unwrap(), "--backend", "tract"], &needle, dir.path());
        refused(&["eval", D3QN, input], &needle, dir.path());
        if at_open {
            refused(&["inspect", input], &needle, dir.path());
        }
    }
}

#[test]
fn a_record_longer_than_the_file_in_a_compressed_chunk_is_read() {
    // A foreign message of zeros, which zstd packs into a small part of its length.
    let dir = tempfile::tempdir().unwrap();
    let (input, out) = (dir.path().join("packed.mcap"), dir.path().join("out.mcap"));
    const ZEROS: usize = 4 << 20;
    write_laid_out(&input, 0..30, |w| {
        let channel = transitions_channel(w);
        let blobs = w.add_channel(0, "/depth", "raw", &BTreeMap::new()).unwrap();
        let header = mcap::records::MessageHeader { channel_id: blobs, sequence: 0, log_time: 0, publish_time: 0 };
        w.write_to_known_channel(&header, &vec![0u8; ZEROS]).unwrap();
        channel
    });
    assert!(fs::metadata(&input).unwrap().len() < ZEROS as u64 / 8, "the message was not compressed");
    augment_ok(&[MODEL, input.to_str().unwrap(), "-o", out.to_str().unwrap(), "--backend", "tract", "--factor", "2"]);
    check_augmented(&input, &out, 2);
    assert_eq!(messages(&out).iter().find(|m| m.topic == "/depth").map(|m| m.data.len()), Some(ZEROS));
}

#[test]
fn observed_indices_that_are_not_dense_from_0_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("out.mcap");
    // Transition 5 twice (so 19 is missing), and transitions 1 to 20 (so 20 is past the count).
    for (name, indices, why) in [
        ("repeated", (0..6).chain(5..19).collect::<Vec<u64>>(), "observed transition 5: a second transition has this index"),
        ("shifted", (1..21).collect(), "observed transition 20: the file has 20 observed transitions"),
    ] {
        let input = dir.path().join(format!("{name}.mcap"));
        write_laid_out(&input, indices, transitions_channel);
        let args = ["augment", MODEL, input.to_str().unwrap(), "-o", out.to_str().unwrap(), "--backend", "tract"];
        refused(&args, why, dir.path());
    }
}

#[test]
fn observed_transitions_in_any_order_of_the_file_are_augmented_as_python_reads_them() {
    // A third party's layout (python_train's test_foreign_file_other_channels_unchunked_shuffled):
    // the indices dense from 0, the file holding them out of order. Its counterfactuals are
    // those of the same transitions in order, their draws being keyed by the index (the dense
    // engine gives a row the same outputs in any batch).
    let dir = tempfile::tempdir().unwrap();
    let mut generated = Vec::new();
    for (name, order) in [("shuffled", (12..30).chain(0..12).collect::<Vec<u64>>()), ("ordered", (0..30).collect())] {
        let (input, out) = (dir.path().join(format!("{name}.mcap")), dir.path().join(format!("{name}.out.mcap")));
        write_laid_out(&input, order.iter().copied(), transitions_channel);
        augment_ok(&[MODEL, input.to_str().unwrap(), "-o", out.to_str().unwrap(), "--backend", "dense", "--factor", "3"]);
        let cfs = check_augmented(&input, &out, 3);
        // Each observed transition has its two counterfactuals, in the order the file holds them.
        let sources: Vec<u64> = cfs.iter().map(|cf| cf.source_index).collect();
        assert_eq!(sources, order.iter().flat_map(|&i| [i, i]).collect::<Vec<u64>>());
        let by_source: BTreeMap<u64, Vec<(u32, Vec<f32>, f32)>> = cfs.iter().fold(BTreeMap::new(), |mut m, cf| {
            m.entry(cf.source_index).or_default().push((cf.discrete_action, cf.next_frame.clone(), cf.reward));
            m
        });
        generated.push(by_source);
    }
    assert_eq!(generated[0], generated[1]);
}

#[test]
fn a_partial_is_stale_when_no_writer_holds_its_lock_whatever_its_process_id() {
    use ctdg_infer::dataset::OutputFile;
    use std::os::fd::AsRawFd;
    let sorted = |mut paths: Vec<PathBuf>| {
        paths.sort();
        paths
    };
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("out.mcap");
    // In a container the tool may be process 1 on every run: a run killed with SIGKILL leaves
    // the very name the next run writes to.
    let ours = dir.path().join(format!(".out.mcap.{}.partial", std::process::id()));
    fs::write(&ours, b"half a file").unwrap();
    // A dead process's id on a file still locked: in two containers sharing the folder, a live
    // writer's id may be nobody's here.
    let live = dir.path().join(format!(".out.mcap.{}.partial", dead_pid()));
    fs::write(&live, b"being written").unwrap();
    let held = fs::File::open(&live).unwrap();
    // SAFETY: flock on a descriptor `held` keeps open.
    assert_eq!(unsafe { libc::flock(held.as_raw_fd(), libc::LOCK_EX | libc::LOCK_NB) }, 0);
    OutputFile::create(&out, &[], "").unwrap().commit().unwrap();
    assert_eq!(listing(dir.path()), sorted(vec![live.clone(), out.clone()]));
    assert!(mcap::Summary::read(&fs::read(&out).unwrap()).is_ok());
    // What this process is writing now is not stale either: a second output to the same
    // destination writes beside the first, and whichever commits last is the file.
    let first = OutputFile::create(&out, &[], "").unwrap();
    let second = OutputFile::create(&out, &[], "").unwrap();
    let beside = dir.path().join(format!(".out.mcap.{}-1.partial", std::process::id()));
    assert_eq!(listing(dir.path()), sorted(vec![ours, beside, live, out.clone()]));
    second.commit().unwrap();
    first.commit().unwrap();
    assert!(mcap::Summary::read(&fs::read(&out).unwrap()).is_ok());
    // Once its writer is gone, the next run removes it.
    drop(held);
    OutputFile::create(&out, &[], "").unwrap().commit().unwrap();
    assert_eq!(listing(dir.path()), vec![out]);
}

#[test]
fn rows_of_an_image_job_are_its_batches_capped_by_their_memory() {
    use ctdg_infer::{augment::AugmentOptions, dataset::Dataset};
    let options = AugmentOptions { factor: 9, ..AugmentOptions::new("unused.mcap".into()) };
    let images = Dataset::open(&repo(IMAGE_DEMO)).unwrap();
    let rows = options.rows(&images, true);
    assert!(rows < options.batch && rows < images.transitions as usize * 8, "{rows} rows");
    assert_eq!(rows, options.rows_per_batch(&images.spec));
    // Numeric batches are far from the cap: `--batch` rows, or every row of the job, a row per
    // counterfactual or, shared, per distinct action drawn: 2 000 transitions of 3 actions,
    // factor 4, draw 1.75 distinct actions each on average (the demo: 3 492 rows).
    let numeric = Dataset::open(&repo(DEMO)).unwrap();
    assert_eq!(options.rows(&numeric, false), options.batch);
    assert_eq!(AugmentOptions { factor: 2, ..options.clone() }.rows(&numeric, false), 2000);
    let four = AugmentOptions { factor: 4, ..options };
    assert_eq!((four.rows(&numeric, true), four.rows(&numeric, false)), (3500, 4096));
}

#[test]
fn a_second_channel_on_a_contract_topic_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("out.mcap");
    let input = dir.path().join("two.mcap");
    // The transitions of a second channel would be copied through unchecked, without counterfactuals.
    write_laid_out(&input, 0..20, |w| {
        let channel = transitions_channel(w);
        let schema = transitions_schema(w);
        let second = w.add_channel(schema, "/ctdg/transitions", "protobuf", &[("camera".into(), "2".into())].into()).unwrap();
        write_transition(w, second, &contract_transition(&ACROBOT, 0, &|_| 0.5));
        channel
    });
    let frames = dir.path().join("two-frames.mcap");
    write_laid_out(&frames, 0..20, |w| {
        let schema = w.add_schema("foxglove.CompressedImage", "protobuf", ctdg_infer::frames::FRAME_DESCRIPTORS).unwrap();
        for camera in ["1", "2"] {
            w.add_channel(schema, "/ctdg/frames", "protobuf", &[("camera".into(), camera.into())].into()).unwrap();
        }
        transitions_channel(w)
    });
    for (input, topic) in [(&input, "/ctdg/transitions"), (&frames, "/ctdg/frames")] {
        let needle = format!("are on `{topic}`; a ctdg dataset has one channel per topic");
        let input = input.to_str().unwrap();
        refused(&["augment", MODEL, input, "-o", out.to_str().unwrap(), "--backend", "tract"], &needle, dir.path());
        refused(&["inspect", input], &needle, dir.path());
    }
}

#[test]
fn augments_a_file_written_from_the_contract_alone() {
    let dir = tempfile::tempdir().unwrap();
    let (input, output) = (dir.path().join("third.mcap"), dir.path().join("third.aug.mcap"));
    write_contract_dataset(&input, 300, |i| (i as f32 * 0.1).sin(), true);
    augment_ok(&[MODEL, input.to_str().unwrap(), "-o", output.to_str().unwrap(), "--backend", "tract", "--factor", "2"]);
    check_augmented(&input, &output, 2);
    let bytes = fs::read(&output).unwrap();
    let summary = mcap::Summary::read(&bytes).unwrap().unwrap();
    assert_eq!(summary.attachment_indexes.len(), 1, "the attachment was not copied");
    assert!(summary.metadata_indexes.iter().any(|m| m.name == "operator"), "foreign metadata dropped");
    let header = mcap::read::LinearReader::new(&bytes).unwrap().next().unwrap().unwrap();
    assert!(matches!(header, mcap::records::Record::Header(h) if h.profile == "ros2"));
}

#[test]
fn default_output_sits_beside_the_input() {
    let dir = tempfile::tempdir().unwrap();
    let input = dir.path().join("run7.mcap");
    fs::copy(repo(DEMO), &input).unwrap();
    augment_ok(&[MODEL, input.to_str().unwrap(), "--backend", "tract", "--factor", "1"]);
    let generated = check_augmented(&input, &dir.path().join("run7.augmented.mcap"), 1);
    assert!(generated.is_empty());
}

/// A `metadata_props` entry as it lies in a model's bytes: ModelProto field 14,
/// length-delimited, a StringStringEntryProto (key 1, value 2). Appending a field to a protobuf
/// message adds an entry.
fn metadata_entry(key: &str, value: &str) -> Vec<u8> {
    fn field(tag: u8, bytes: &[u8]) -> Vec<u8> {
        let mut out = vec![tag];
        let mut n = bytes.len();
        while n >= 0x80 {
            out.push((n as u8 & 0x7f) | 0x80);
            n >>= 7;
        }
        out.push(n as u8);
        out.extend_from_slice(bytes);
        out
    }
    field(0x72, &[field(0x0a, key.as_bytes()), field(0x12, value.as_bytes())].concat())
}

/// A copy of the shipped model with a contract key set to `value`: its entry, if any, cut out
/// of the file's bytes and a new one appended (a key twice is refused).
fn model_with(dir: &Path, key: &str, value: &str) -> PathBuf {
    let mut bytes = fs::read(repo(MODEL)).unwrap();
    if let Some(old) = ctdg_infer::onnx::ModelInfo::read(&repo(MODEL)).unwrap().metadata.get(key) {
        let old = metadata_entry(key, old);
        let at = bytes.windows(old.len()).position(|w| w == old).expect("the entry is in the file");
        bytes.drain(at..at + old.len());
    }
    bytes.extend(metadata_entry(key, value));
    let path = dir.join(format!("{}.onnx", key.replace('.', "_")));
    fs::write(&path, bytes).unwrap();
    path
}

/// A copy of `model` (of opset 18) declaring the default domain's opset `version`:
/// ModelProto.opset_import = 8, an OperatorSetIdProto with domain "" (1) and version (2).
fn model_of_opset(dir: &Path, model: &str, version: u8) -> PathBuf {
    let mut bytes = fs::read(repo(model)).unwrap();
    let import = [0x42, 0x04, 0x0a, 0x00, 0x10, 18];
    let at = bytes.windows(import.len()).position(|w| w == import).expect("the opset import is in the file");
    bytes[at + import.len() - 1] = version;
    let path = dir.join(format!("opset{version}-{}", Path::new(model).file_name().unwrap().to_str().unwrap()));
    fs::write(&path, bytes).unwrap();
    path
}

#[test]
fn refuses_bad_input_before_writing_anything() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let out = d.join("out.mcap");
    let o = out.to_str().unwrap();
    let stack = model_with(d, "ctdg.stack_len", "4");
    let actions = model_with(d, "ctdg.action_space", "box:6:-1:1");
    let kind = model_with(d, "ctdg.kind", "policy");
    let framework = model_with(d, "ctdg.framework", "banana");
    let model_id = model_with(d, "ctdg.model_id", " ");
    let version = model_with(d, "ctdg.format_version", "2");
    let old_opset = model_of_opset(d, MODEL, 9);
    let twice = d.join("twice.onnx");
    fs::write(&twice, [fs::read(repo(MODEL)).unwrap(), metadata_entry("ctdg.kind", "policy")].concat()).unwrap();
    let truncated = d.join("truncated.mcap");
    let demo = fs::read(repo(DEMO)).unwrap();
    fs::write(&truncated, &demo[..demo.len() / 2]).unwrap();
    let cut_footer = d.join("cut_footer.mcap");
    fs::write(&cut_footer, &demo[..demo.len() - 12]).unwrap();
    let text_file = d.join("notes.mcap");
    fs::write(&text_file, "just some text, not MCAP\n").unwrap();
    let no_record = d.join("no_record.mcap");
    write_contract_dataset(&no_record, 20, |_| 0.5, false);
    let missing = d.join("missing.mcap");
    let cases: Vec<(Vec<&str>, &str)> = vec![
        (vec![stack.to_str().unwrap(), DEMO], "stack_len: model `4`, dataset `2`"),
        (vec![actions.to_str().unwrap(), DEMO], "action_space: model `box:6:-1:1`, dataset `discrete:3`"),
        (vec![kind.to_str().unwrap(), DEMO], "not a counterfactual model"),
        (vec![framework.to_str().unwrap(), DEMO], "`ctdg.framework` is `banana`, not one of `wre-ctdg`, `s-ctdg` and `dynamics`"),
        (vec![model_id.to_str().unwrap(), DEMO], "`ctdg.model_id` is absent or empty"),
        (vec![version.to_str().unwrap(), DEMO], "contract version `2`"),
        (vec![twice.to_str().unwrap(), DEMO], "metadata key `ctdg.kind` appears twice (`counterfactual`, `policy`)"),
        (vec![old_opset.to_str().unwrap(), DEMO], "opset 9: the contract's models are opset 17 or later"),
        (vec![MODEL, truncated.to_str().unwrap()], "truncated MCAP"),
        (vec![MODEL, cut_footer.to_str().unwrap()], "truncated MCAP"),
        (vec![MODEL, text_file.to_str().unwrap()], "not an MCAP file"),
        (vec![MODEL, MODEL], "not an MCAP file"),
        (vec![DEMO, DEMO], "not an ONNX model"),
        // Both bad: the model's error comes first, though the dataset is checked beside it.
        (vec![DEMO, truncated.to_str().unwrap()], "not an ONNX model"),
        (vec![MODEL, no_record.to_str().unwrap()], "no `ctdg.dataset` metadata record"),
        (vec![MODEL, DEMO, "--factor", "0"], "0 is outside 1..=4294967295"),
        (vec![MODEL, missing.to_str().unwrap()], "No such file"),
    ];
    for (args, needle) in cases {
        let args = [&["augment"][..], &args, &["-o", o, "--backend", "tract"]].concat();
        refused(&args, needle, d);
    }
}

#[test]
fn refuses_an_already_augmented_file_and_the_input_as_output() {
    let dir = tempfile::tempdir().unwrap();
    let once = dir.path().join("once.mcap");
    augment_ok(&[MODEL, DEMO, "-o", once.to_str().unwrap(), "--backend", "tract"]);
    let twice = dir.path().join("twice.mcap");
    refused(&["augment", MODEL, once.to_str().unwrap(), "-o", twice.to_str().unwrap()], "already has a `/ctdg/counterfactuals`", dir.path());
    // Generated frames alone: the output's own channel of that topic would be a second one.
    let frames = dir.path().join("generated-frames.mcap");
    write_laid_out(&frames, 0..10, |w| {
        let images = w.add_schema("foxglove.CompressedImage", "protobuf", ctdg_infer::frames::FRAME_DESCRIPTORS).unwrap();
        w.add_channel(images, "/ctdg/counterfactual_frames", "protobuf", &BTreeMap::new()).unwrap();
        transitions_channel(w)
    });
    refused(&["augment", MODEL, frames.to_str().unwrap(), "-o", twice.to_str().unwrap()], "already has a `/ctdg/counterfactual_frames`", dir.path());
    let original = dir.path().join("original.mcap");
    fs::copy(repo(DEMO), &original).unwrap();
    refused(&["augment", MODEL, original.to_str().unwrap(), "-o", original.to_str().unwrap()], "it is the input", dir.path());
}

#[test]
fn non_finite_outputs_are_counted_and_nothing_is_written() {
    // tests/data/make_models.py: finite weights, and one ±inf or NaN per predicted row, in the
    // last state dimension, on both pure-Rust engines.
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("out.mcap");
    for backend in ["tract", "dense"] {
        refused(
            &["augment", "tests/data/inf-model.onnx", DEMO, "-o", out.to_str().unwrap(), "--backend", backend],
            "the model produced 6000 non-finite output values (first at observed transition 0)",
            dir.path(),
        );
    }
}

/// A weight that is NaN is a damaged model, refused as it is read, by name, for every command:
/// the engines would not agree on what it makes (tract's Tanh turns NaN finite).
#[test]
fn a_model_whose_weights_hold_nan_is_refused_as_it_is_read() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("out.mcap");
    for args in [
        vec!["augment", "tests/data/nan-model.onnx", DEMO, "-o", out.to_str().unwrap()],
        vec!["inspect", "tests/data/nan-model.onnx"],
        vec!["bench", "tests/data/nan-model.onnx", "--seconds", "0.01"],
    ] {
        refused(&args, "damaged ONNX model: constant `bias` holds NaN (value 5 of 6)", dir.path());
    }
}

#[test]
fn non_finite_inputs_are_refused_with_their_index() {
    let dir = tempfile::tempdir().unwrap();
    let input = dir.path().join("nan.mcap");
    write_contract_dataset(&input, 30, |i| if i == 17 { f32::NAN } else { 0.1 }, true);
    let out = dir.path().join("out.mcap");
    refused(
        &["augment", MODEL, input.to_str().unwrap(), "-o", out.to_str().unwrap(), "--backend", "tract"],
        // Transition 16's next frame is transition 17's frame.
        "observed transition 16: `next_frame` holds the non-finite value NaN",
        dir.path(),
    );
}

#[test]
fn inspect_reports_models_and_datasets() {
    let out = ctdg(&["inspect", MODEL]);
    let stdout = text(&out.stdout);
    assert!(out.status.success(), "{}", text(&out.stderr));
    for needle in ["ctdg.framework", "s-ctdg", "cf_next_state", "[batch, 2, 6]"] {
        assert!(stdout.contains(needle), "`{needle}` missing from:\n{stdout}");
    }
    let out = ctdg(&["inspect", DEMO, "--json"]);
    assert!(out.status.success(), "{}", text(&out.stderr));
    let report: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(report["kind"], "dataset");
    assert_eq!(report["dataset"]["env"], "Acrobot-v1");
    let observed = messages(&repo(DEMO)).iter().filter(|m| m.topic == "/ctdg/transitions").count();
    assert_eq!(report["transitions"], observed as u64);
    assert!(report["end_ns"].as_u64() > report["start_ns"].as_u64());
    assert!(report.get("frame_reach").is_none(), "numeric states have no frames");
    // Image states: the frames, and how far back the transitions name them, counted by hand.
    let frames = messages(&repo(IMAGE_DEMO));
    let mut place = std::collections::HashMap::new();
    let mut reach = 0;
    for m in &frames {
        match m.topic.as_str() {
            "/ctdg/frames" => {
                let id: u64 = ctdg_infer::frames::CompressedImage::decode(&m.data[..]).unwrap().frame_id.parse().unwrap();
                place.insert(id, place.len());
            }
            _ => {
                let t = proto::Transition::decode(&m.data[..]).unwrap();
                for id in t.state_frames.iter().chain([&t.next_frame_id]) {
                    reach = reach.max(place.len() - place[id]);
                }
            }
        }
    }
    let out = ctdg(&["inspect", IMAGE_DEMO, "--json"]);
    let report: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!((report["frame_reach"]["frames"].as_u64(), report["frame_reach"]["reach"].as_u64()), (Some(place.len() as u64), Some(reach as u64)));
    assert!(text(&ctdg(&["inspect", IMAGE_DEMO]).stdout).contains(&format!("frames: {}, named up to {reach} back", place.len())));
    let out = ctdg(&["inspect", MODEL, "--json"]);
    let report: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(report["contract"]["ctdg.kind"], "counterfactual");
    assert_eq!(report["inputs"][0]["shape"][0], "batch");
    let dir = tempfile::tempdir().unwrap();
    let junk = dir.path().join("junk.bin");
    fs::write(&junk, [0xffu8; 64]).unwrap();
    refused(&["inspect", junk.to_str().unwrap()], "neither an MCAP dataset nor an ONNX model", dir.path());
    refused(&["inspect", dir.path().to_str().unwrap()], "is a directory, not a dataset or model file", dir.path());
    // A model it can read but not accept is called a damaged model, not neither kind of file.
    let damaged = text(&ctdg(&["inspect", "tests/data/nan-model.onnx"]).stderr);
    assert!(damaged.contains("damaged ONNX model") && !damaged.contains("neither"), "{damaged}");
}

/// A model's report ends by saying whether the tool of its `ctdg.kind` takes it, in the words
/// that tool refuses it with.
#[test]
fn inspect_says_whether_augment_or_eval_takes_a_model() {
    let dir = tempfile::tempdir().unwrap();
    let last_line = |model: &str| {
        let out = ctdg(&["inspect", model]);
        assert!(out.status.success(), "{}", text(&out.stderr));
        let stdout = text(&out.stdout);
        assert!(!stdout.ends_with("\n\n"), "a blank line ends the report:\n{stdout}");
        stdout.trim_end().lines().last().unwrap().to_string()
    };
    let check = |model: &str| -> serde_json::Value {
        let out = ctdg(&["inspect", model, "--json"]);
        serde_json::from_slice::<serde_json::Value>(&out.stdout).unwrap()["contract_check"].clone()
    };
    assert!(last_line(MODEL).starts_with("contract: augment takes it"));
    assert_eq!(check(MODEL), serde_json::json!({"tool": "augment", "accepted": true, "why": null}));
    assert_eq!(last_line(D3QN), "contract: eval takes it");
    let o = dir.path().join("out.mcap");
    let no_id = model_with(dir.path(), "ctdg.model_id", "");
    let as_policy = model_with(dir.path(), "ctdg.kind", "policy");
    for (model, tool, command) in [
        (&no_id, "augment", vec!["augment", no_id.to_str().unwrap(), DEMO, "-o", o.to_str().unwrap()]),
        (&as_policy, "eval", vec!["eval", as_policy.to_str().unwrap(), "--episodes", "1"]),
    ] {
        let m = model.to_str().unwrap();
        let reported = check(m);
        assert_eq!((reported["tool"].as_str(), reported["accepted"].as_bool()), (Some(tool), Some(false)), "{reported}");
        let why = reported["why"].as_str().unwrap();
        assert_eq!(last_line(m), format!("contract: {tool} refuses it: {why}"));
        let out = ctdg(&command);
        assert!(!out.status.success() && text(&out.stderr).contains(&format!("{m}: {why}")), "{}", text(&out.stderr));
    }
    let neither = model_with(dir.path(), "ctdg.kind", "banana");
    let line = last_line(neither.to_str().unwrap());
    assert_eq!(line, "contract: neither augment nor eval takes it: `ctdg.kind` is `banana`: augment takes `counterfactual`, eval `policy`");
}

#[test]
fn auto_takes_the_fastest_engine_that_opens_and_says_why() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("out.mcap");
    let o = out.to_str().unwrap();
    // The S-CTDG's products are 461 columns wide on average: on a CPU with AVX2 + FMA or
    // AVX-512 the batched dense engine keeps up with ONNX Runtime's CPU provider on them, on
    // others it comes after it.
    // The demo's job is 3 500 rows (AugmentOptions::rows: 2 000 transitions of 3 actions, factor
    // 4, 1.75 distinct actions drawn each), at or above dense_from_rows with AVX-512 only.
    let kernel = ctdg_infer::backend::dense::Kernel::detect();
    let from = ctdg_infer::backend::dense_from_rows(kernel);
    let vector = kernel != ctdg_infer::backend::dense::Kernel::Portable;
    let dense_first = vector && 3500 >= from;
    // No library at all: the dense engines, since the S-CTDG is a graph of dense layers.
    let run = ctdg(&["augment", MODEL, DEMO, "-o", o, "--ort-lib", "/nonexistent/libonnxruntime.so"]);
    assert!(run.status.success(), "{}", text(&run.stderr));
    let stderr = text(&run.stderr);
    assert!(stderr.contains("backend: dense (CPU, batched"), "{stderr}");
    assert!(stderr.contains("ort-cuda unavailable: no usable ONNX Runtime library"), "{stderr}");
    assert_eq!(stderr.contains("ort-cpu unavailable"), !dense_first, "{stderr}");
    assert!(text(&run.stdout).contains("backend dense"));
    // A CPU-only library (the `onnxruntime` wheel the test command installs): its CPU provider,
    // or with AVX2 or AVX-512 the dense engine, saying why.
    let run = ctdg(&["augment", MODEL, DEMO, "-o", o]);
    if ort_or_skip(&run) {
        let stderr = text(&run.stderr);
        let cuda_here = stderr.contains("backend: ort-cuda");
        let cpu = if dense_first { "products 461 columns wide on average, at least 256" } else { "backend: ort-cpu" };
        assert!(cuda_here || (stderr.contains(cpu) && stderr.contains("no CUDA execution provider in ONNX Runtime")), "{stderr}");
    }
    // Batches under dense_from_rows (2048 rows with AVX-512, 4096 with AVX2), asked for or all
    // the data holds (2000 transitions, one counterfactual each): ONNX Runtime's CPU provider,
    // which outruns the dense engine there.
    for small in [&["--batch", "512"][..], &["--factor", "2"]] {
        let run = ctdg(&[&["augment", MODEL, DEMO, "-o", o][..], small].concat());
        let stderr = text(&run.stderr);
        assert!(run.status.success(), "{stderr}");
        if vector && !stderr.contains("backend: ort-cuda") {
            let rows = if small[0] == "--batch" { format!("batches of 512 rows, under the {from}") } else { "batches of 2000 rows".into() };
            let without_library = stderr.contains("ort-cpu unavailable") && std::env::var_os("CTDG_REQUIRE_ORT").is_none();
            let engine = if without_library { "backend: dense" } else { "backend: ort-cpu" };
            assert!(stderr.contains(engine) && stderr.contains(&rows), "{small:?}: {stderr}");
        }
    }
    // Asked for explicitly, CUDA is never replaced by the CPU.
    let before = listing(dir.path());
    let cuda_out = dir.path().join("cuda.mcap");
    let missing = "/nonexistent/libonnxruntime.so";
    let run = ctdg(&["augment", MODEL, DEMO, "-o", cuda_out.to_str().unwrap(), "--backend", "ort-cuda", "--ort-lib", missing]);
    assert!(!run.status.success());
    assert!(text(&run.stderr).contains("no usable ONNX Runtime library"), "{}", text(&run.stderr));
    assert_eq!(listing(dir.path()), before);
}

#[test]
fn a_too_old_onnx_runtime_is_refused_naming_both_versions() {
    let dir = tempfile::tempdir().unwrap();
    let lib = dir.path().join("libonnxruntime.so.1.20.0");
    let cc = Command::new("cc")
        .args(["-shared", "-fPIC", "-o", lib.to_str().unwrap(), "tests/data/old_ort.c"])
        .status()
        .expect("a C compiler (it also builds the mcap crate's zstd)");
    assert!(cc.success());
    let out = dir.path().join("out.mcap");
    refused(
        &["augment", MODEL, DEMO, "-o", out.to_str().unwrap(), "--backend", "ort-cpu", "--ort-lib", lib.to_str().unwrap()],
        "expected version >= '1.31.x', but got '1.20.0'",
        dir.path(),
    );
}

#[test]
fn bench_reports_throughput_against_the_peak_and_the_measured_ceiling() {
    let out = ctdg(&["bench", MODEL, "--backend", "tract", "--batch", "1,64", "--seconds", "0.2", "--json"]);
    assert!(out.status.success(), "{}", text(&out.stderr));
    let report: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    // A rate was measured (how fast is the benchmarks' business).
    let ceiling = report["ceiling"]["gflops"].as_f64().unwrap();
    assert!(ceiling > 0.0, "{report}");
    // The peak is its stated product, and no measured matrix product exceeds it.
    let peak = &report["peak"];
    let product = peak["cores"].as_f64().unwrap()
        * peak["ghz"].as_f64().unwrap()
        * peak["fma_units"].as_f64().unwrap()
        * peak["lanes"].as_f64().unwrap()
        * 2.0;
    assert!((peak["gflops"].as_f64().unwrap() - product).abs() < 1e-6 * product, "{peak}");
    assert!(ceiling < peak["gflops"].as_f64().unwrap(), "the best MatMul {ceiling} GFLOP/s is above the peak: {peak}");
    // The shipped MLP: 24 -> 512 -> 512 -> 512 -> 256 -> (6, 1), two FLOPs per multiply-add.
    let flops = 2 * (24 * 512 + 512 * 512 * 2 + 512 * 256 + 256 * 6 + 256);
    assert_eq!(report["flops_per_row"], flops);
    let results = report["results"].as_array().unwrap();
    assert_eq!(results.len(), 2);
    for (r, batch) in results.iter().zip([1, 64]) {
        let m = &r["measurement"];
        assert_eq!(m["backend"], "tract");
        assert_eq!(m["batch"], batch);
        assert!(m["median_us"].as_f64().unwrap() <= m["p99_us"].as_f64().unwrap());
        // The ceiling is at least the model's fastest run, which its mean rate cannot pass.
        let share = r["share_of_ceiling"].as_f64().unwrap();
        assert!(share > 0.0 && share <= 1.0 + 1e-9, "{r}");
        let share = r["share_of_peak"].as_f64().unwrap();
        assert!(share > 0.0 && share < 1.0, "{r}");
    }
    // `auto` names no CPU engine: its shares are of every engine's product, not of one.
    let out = ctdg(&["bench", MODEL, "--backend", "auto", "--batch", "8", "--seconds", "0.05", "--json"]);
    assert!(out.status.success(), "{}", text(&out.stderr));
    let report: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let engines: Vec<&str> = report["ceiling"]["per_backend"].as_array().unwrap().iter().map(|b| b[0].as_str().unwrap()).collect();
    assert!(engines.contains(&"dense") && engines.contains(&"tract"), "{report}");
    // One run gives the table and, with --export-json, the same figures as JSON.
    let dir = tempfile::tempdir().unwrap();
    let exported = dir.path().join("bench.json");
    let table = ctdg(&["bench", MODEL, "--backend", "tract", "--batch", "8", "--seconds", "0.1", "--export-json", exported.to_str().unwrap()]);
    assert!(table.status.success(), "{}", text(&table.stderr));
    let stdout = text(&table.stdout);
    assert!(stdout.contains("peak:") && stdout.contains("best MatMul:") && stdout.contains("%peak"), "{stdout}");
    let report: serde_json::Value = serde_json::from_slice(&std::fs::read(&exported).unwrap()).unwrap();
    let m = &report["results"][0]["measurement"];
    let line = format!("{:9} {:>6} {:>9.1} µs", "tract", 8, m["median_us"].as_f64().unwrap());
    assert!(stdout.contains(&line), "`{line}` not in:\n{stdout}");
    assert_eq!(listing(dir.path()), std::slice::from_ref(&exported));
    // A destination that cannot be written is refused before the runs (30 s each), and
    // leaves nothing.
    std::fs::create_dir(dir.path().join("taken")).unwrap();
    let model = dir.path().join("model.onnx");
    std::fs::copy(repo(MODEL), &model).unwrap();
    for (destination, why) in [
        ("no/such/dir/bench.json", "does not exist"),
        ("taken", "it exists and is a directory"),
        ("bench.json/", "a path ending in `/` or `/.` names a directory"),
        ("missing.json/.", "a path ending in `/` or `/.` names a directory"),
        ("model.onnx", "it is the input"),
    ] {
        let path = dir.path().join(destination);
        let args = ["bench", model.to_str().unwrap(), "--backend", "tract", "--batch", "8", "--seconds", "30", "--export-json", path.to_str().unwrap()];
        refused(&args, why, dir.path());
    }
    assert_eq!(std::fs::read(&model).unwrap(), std::fs::read(repo(MODEL)).unwrap());
}

/// `bench --backend A,B` measures each backend named or ends at once, before any timing
/// (`--seconds 120` would take minutes), naming the one that cannot; `all` leaves such a
/// backend out, and refuses a model that none runs; a graph's declared batch is the only one it
/// is timed at; the report names a model by any path.
#[test]
fn bench_runs_what_it_is_asked_for_or_says_why_not() {
    let dir = tempfile::tempdir().unwrap();
    // The dense engines refuse the image S-CTDG on every CPU (its `Expand`).
    let args = ["bench", IMAGE_MODEL, "--backend", "tract,dense", "--batch", "1", "--seconds", "120"];
    let started = std::time::Instant::now();
    refused(&args, &format!("dense cannot run {IMAGE_MODEL} at batch 1: "), dir.path());
    assert!(started.elapsed().as_secs() < 60, "refused after {:?}, past tract's timing", started.elapsed());
    // The D3QN with an operator no engine has, in place of its `Relu`s.
    let bytes = fs::read(repo(D3QN)).unwrap();
    let relus: Vec<usize> = bytes.windows(4).enumerate().filter(|(_, w)| w == b"Relu").map(|(at, _)| at).collect();
    assert!(!relus.is_empty(), "the D3QN has Relu nodes");
    let mut unknown = bytes.clone();
    relus.into_iter().for_each(|at| unknown[at + 3] = b'x');
    let relx = dir.path().join("relx.onnx");
    fs::write(&relx, unknown).unwrap();
    let exported = dir.path().join("bench.json");
    let args = ["bench", relx.to_str().unwrap(), "--batch", "8", "--seconds", "30", "--export-json", exported.to_str().unwrap()];
    refused(&args, &format!("no backend could run {} (tract: ", relx.display()), dir.path());
    refused(&args, "; dense: not a dense graph: ", dir.path());
    // A graph that declares its batch fixed at 1 (the first `batch` dim, the input's, made
    // dim_value 1 and a 3-byte denotation: the same length, so no enclosing length changes).
    let dim = [&[0x0a, 0x07, 0x12, 0x05][..], b"batch"].concat();
    let at = bytes.windows(dim.len()).position(|w| w == dim).expect("a symbolic batch dim");
    let mut fixed = bytes.clone();
    fixed.splice(at..at + dim.len(), [&[0x0a, 0x07, 0x08, 0x01, 0x1a, 0x03][..], b"row"].concat());
    let fixed_path = dir.path().join("fixed.onnx");
    fs::write(&fixed_path, fixed).unwrap();
    let f = fixed_path.to_str().unwrap();
    refused(&["bench", f, "--backend", "tract", "--batch", "1,8", "--seconds", "30"], "input `state` declares a fixed batch of 1: a run of 8 rows", dir.path());
    let out = ctdg(&["bench", f, "--backend", "tract", "--batch", "1", "--seconds", "0.01", "--json"]);
    assert!(out.status.success(), "{}", text(&out.stderr));
    // A path that is not UTF-8 is reported as the file system's bytes shown lossily.
    use std::os::unix::ffi::OsStrExt as _;
    let odd = dir.path().join(std::ffi::OsStr::from_bytes(b"\xff.onnx"));
    fs::copy(repo(D3QN), &odd).unwrap();
    let out = Command::new(env!("CARGO_BIN_EXE_ctdg-infer"))
        .arg("bench")
        .arg(&odd)
        .args(["--backend", "dense", "--batch", "8", "--seconds", "0.01", "--json"])
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", text(&out.stderr));
    let report: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert!(report["model"].as_str().unwrap().ends_with("/\u{fffd}.onnx"), "{}", report["model"]);
    assert!(report["skipped"].as_array().unwrap().is_empty());
}

#[test]
fn bench_and_augment_run_the_dense_engines_on_graphs_of_dense_layers() {
    let out = ctdg(&["bench", D3QN, "--backend", "dense,tract", "--batch", "1,8", "--seconds", "0.1", "--json"]);
    assert!(out.status.success(), "{}", text(&out.stderr));
    let report: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let measured: Vec<(String, u64)> = report["results"]
        .as_array()
        .unwrap()
        .iter()
        .map(|r| (r["measurement"]["backend"].as_str().unwrap().to_string(), r["measurement"]["batch"].as_u64().unwrap()))
        .collect();
    assert_eq!(measured, [("dense".into(), 1), ("dense".into(), 8), ("tract".into(), 1), ("tract".into(), 8)]);
    // The S-CTDG's four inputs run on the batched dense engine, in bench and in augment, and
    // its counterfactuals agree with tract's.
    let out = ctdg(&["bench", MODEL, "--backend", "dense", "--batch", "64", "--seconds", "0.05", "--json"]);
    assert!(out.status.success(), "{}", text(&out.stderr));
    let report: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(report["results"][0]["measurement"]["backend"], "dense", "{report}");
    let dir = tempfile::tempdir().unwrap();
    let (dense, tract) = (dir.path().join("dense.mcap"), dir.path().join("tract.mcap"));
    let run = ctdg(&["augment", MODEL, DEMO, "-o", dense.to_str().unwrap(), "--backend", "dense"]);
    assert!(run.status.success(), "{}", text(&run.stderr));
    assert!(text(&run.stderr).contains("dense (CPU, batched"), "{}", text(&run.stderr));
    augment_ok(&[MODEL, DEMO, "-o", tract.to_str().unwrap(), "--backend", "tract"]);
    let (a, b) = (check_augmented(&repo(DEMO), &dense, 4), check_augmented(&repo(DEMO), &tract, 4));
    for (a, b) in a.iter().zip(&b) {
        assert_eq!(a.discrete_action, b.discrete_action);
        for (x, y) in a.next_frame.iter().chain([&a.reward]).zip(b.next_frame.iter().chain([&b.reward])) {
            assert!((x - y).abs() <= 1e-5 * (1.0 + y.abs()), "dense {x} vs tract {y}");
        }
    }
}

/// An output augment does not read (§2.1's optional `noise`, here by a Gather the dense engines
/// lack) is not computed: the dense engines run the graph, in augment and in bench, and write
/// what tract writes.
#[test]
fn an_output_augment_does_not_read_is_not_asked_of_the_engine() {
    let model = "tests/data/noise-output-model.onnx";
    let dir = tempfile::tempdir().unwrap();
    let (dense, tract) = (dir.path().join("dense.mcap"), dir.path().join("tract.mcap"));
    let run = ctdg(&["augment", model, DEMO, "-o", dense.to_str().unwrap(), "--backend", "dense"]);
    assert!(run.status.success(), "{}", text(&run.stderr));
    augment_ok(&[model, DEMO, "-o", tract.to_str().unwrap(), "--backend", "tract"]);
    let (a, b) = (check_augmented(&repo(DEMO), &dense, 4), check_augmented(&repo(DEMO), &tract, 4));
    assert_eq!(a, b);
    let out = ctdg(&["bench", model, "--backend", "dense", "--batch", "8", "--seconds", "0.01", "--json"]);
    assert!(out.status.success(), "{}", text(&out.stderr));
}

#[test]
fn output_is_byte_identical_across_thread_counts_and_runs() {
    let dir = tempfile::tempdir().unwrap();
    let run = |name: &str, threads: &str| {
        let path = dir.path().join(name);
        augment_ok(&[MODEL, DEMO, "-o", path.to_str().unwrap(), "--backend", "tract", "--threads", threads, "--batch", "512"]);
        fs::read(path).unwrap()
    };
    let one = run("one.mcap", "1");
    assert!(one == run("two.mcap", "2"), "the output depends on the thread count");
    assert!(one == run("again.mcap", "1"), "the output differs between two runs");
}

const D3QN: &str = "models/acrobot/cql.onnx";

#[derive(serde::Deserialize)]
struct PolicyGolden {
    inputs: BTreeMap<String, GoldenTensor>,
    outputs: BTreeMap<String, serde_json::Value>,
}

#[test]
fn the_policy_api_matches_torch_and_keeps_its_frame_stack() {
    use ctdg_infer::policy::{Action, Policy};
    let golden: PolicyGolden = serde_json::from_str(&fs::read_to_string(repo("models/acrobot/cql.golden.json")).unwrap()).unwrap();
    let states = &golden.inputs["state"];
    let q: Vec<f32> = serde_json::from_value(golden.outputs["q_values"]["data"].clone()).unwrap();
    let actions: Vec<u32> = serde_json::from_value(golden.outputs["action"]["data"].clone()).unwrap();
    let mut policy = Policy::load(&repo(D3QN)).unwrap();
    assert_eq!(policy.engine().0, "dense", "{}", policy.engine().1);
    let n = policy.state_len();
    // One state at a time, as a controller calls it.
    for (row, state) in states.data.chunks_exact(n).enumerate() {
        assert_eq!(policy.act(state).unwrap(), Action::Discrete(actions[row]));
        for (got, want) in policy.q_values().unwrap().iter().zip(&q[row * 3..row * 3 + 3]) {
            assert!((got - want).abs() <= 1e-4 * (1.0 + want.abs()), "{got} vs torch {want}");
        }
    }
    // The batch form agrees.
    let (mut discrete, mut boxed) = (Vec::new(), Vec::new());
    policy.act_batch(&states.data, &mut discrete, &mut boxed).unwrap();
    assert_eq!(discrete, actions);
    assert!(boxed.is_empty());
    // A frame stack fed the golden rows' frames gives the same states.
    let mut stack = policy.frame_stack();
    stack.reset(&states.data[..6]);
    stack.push(&states.data[6..12]);
    assert_eq!(stack.state(), &states.data[..12]);
    // Wrong inputs are refused, not run.
    assert!(policy.act(&[0.0; 5]).unwrap_err().to_string().contains("a state of this policy is 12 floats"));
    let err = Policy::load(&repo(MODEL)).err().expect("a counterfactual model is not a policy").to_string();
    assert!(err.contains("not `policy`"), "{err}");
}

/// Counts the allocations each thread makes, so a test can see that a call made none, and
/// keeps the largest single request of any thread, so a test can bound it.
struct CountingAllocator;

thread_local! {
    static ALLOCATIONS: std::cell::Cell<u64> = const { std::cell::Cell::new(0) };
}

static LARGEST: std::sync::atomic::AtomicUsize = std::sync::atomic::AtomicUsize::new(0);

// SAFETY: every call is passed to the system allocator unchanged; the count is a plain
// thread-local and the maximum an atomic, neither of which allocates.
unsafe impl std::alloc::GlobalAlloc for CountingAllocator {
    unsafe fn alloc(&self, layout: std::alloc::Layout) -> *mut u8 {
        let _ = ALLOCATIONS.try_with(|n| n.set(n.get() + 1));
        LARGEST.fetch_max(layout.size(), std::sync::atomic::Ordering::Relaxed);
        unsafe { std::alloc::System.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: std::alloc::Layout) {
        unsafe { std::alloc::System.dealloc(ptr, layout) }
    }
}

#[global_allocator]
static ALLOCATOR: CountingAllocator = CountingAllocator;

/// The shipped policies: `act` runs on the dense engine, allocates nothing after its first
/// call, and agrees with tract's plan and with torch's golden outputs.
#[test]
fn act_makes_no_allocation_and_agrees_with_tract_and_torch() {
    use ctdg_infer::{
        backend::{BackendChoice, BackendOptions},
        policy::{Action, Policy},
    };
    let tract = BackendOptions { threads: Some(1), ..Default::default() };
    for (model, golden, output) in [
        (D3QN, "models/acrobot/cql.golden.json", "q_values"),
        ("models/halfcheetah/td3.onnx", "models/halfcheetah/td3.golden.json", "action"),
        ("models/ant/td3bc.onnx", "models/ant/td3bc.golden.json", "action"),
    ] {
        let golden: PolicyGolden = serde_json::from_str(&fs::read_to_string(repo(golden)).unwrap()).unwrap();
        let want: Vec<f32> = serde_json::from_value(golden.outputs[output]["data"].clone()).unwrap();
        let mut dense = Policy::load(&repo(model)).unwrap();
        let mut planned = Policy::load_with(&repo(model), BackendChoice::Tract, &tract).unwrap();
        assert_eq!(dense.engine().0, "dense", "{model}: {}", dense.engine().1);
        assert_eq!(planned.engine().0, "tract");
        let n = dense.state_len();
        let width = want.len() / (golden.inputs["state"].data.len() / n);
        // TD3's action, or D3QN's Q-values.
        let raw = |policy: &mut Policy, state: &[f32]| -> Vec<f32> {
            if let Action::Box(values) = policy.act(state).unwrap() {
                return values.to_vec();
            }
            policy.q_values().unwrap().to_vec()
        };
        for (row, state) in golden.inputs["state"].data.chunks_exact(n).enumerate() {
            let (got, plan) = (raw(&mut dense, state), raw(&mut planned, state));
            for ((g, p), w) in got.iter().zip(&plan).zip(&want[row * width..(row + 1) * width]) {
                assert!((g - w).abs() <= 1e-4 * (1.0 + w.abs()), "{model}: dense {g} vs torch {w}");
                assert!((g - p).abs() <= 1e-5 * (1.0 + p.abs()), "{model}: dense {g} vs tract {p}");
            }
        }
        // Asked for by name, the dense engine serves batches too, and agrees with tract's.
        let states = &golden.inputs["state"].data;
        let mut by_name = Policy::load_with(&repo(model), BackendChoice::Dense, &tract).unwrap();
        assert_eq!(by_name.engine().0, "dense");
        let ((mut a, mut x), (mut b, mut y)) = ((Vec::new(), Vec::new()), (Vec::new(), Vec::new()));
        by_name.act_batch(states, &mut a, &mut x).unwrap();
        planned.act_batch(states, &mut b, &mut y).unwrap();
        assert_eq!(a, b, "{model}: dense and tract choose different actions");
        if x.is_empty() {
            (x, y) = (by_name.q_values().unwrap().to_vec(), planned.q_values().unwrap().to_vec());
        }
        assert_eq!(x.len(), want.len());
        for (g, p) in x.iter().zip(&y) {
            assert!((g - p).abs() <= 1e-5 * (1.0 + p.abs()), "{model}: dense batch {g} vs tract {p}");
        }
        let state = golden.inputs["state"].data[..n].to_vec();
        dense.act(&state).unwrap();
        let before = ALLOCATIONS.with(|a| a.get());
        for _ in 0..100 {
            std::hint::black_box(dense.act(std::hint::black_box(&state)).unwrap());
        }
        assert_eq!(ALLOCATIONS.with(|a| a.get()) - before, 0, "{model}: act allocated");
        // The check can see an allocation: tract's plan makes some on every call.
        let before = ALLOCATIONS.with(|a| a.get());
        planned.act(&state).unwrap();
        assert!(ALLOCATIONS.with(|a| a.get()) > before, "the counter saw nothing");
    }
}

#[test]
fn eval_rolls_out_in_parallel_without_changing_the_result() {
    let run = |parallel: &str, episodes: &str, seed: &str| {
        let args = ["eval", D3QN, "--env", "acrobot", "--episodes", episodes, "--parallel", parallel, "--seed", seed, "--backend", "tract"];
        let out = ctdg(&[&args[..], &["--json"]].concat());
        assert!(out.status.success(), "{}", text(&out.stderr));
        serde_json::from_slice::<serde_json::Value>(&out.stdout).unwrap()
    };
    let (one, many) = (run("1", "24", "3"), run("10", "24", "3"));
    assert_eq!(one["episodes"], 24);
    assert_eq!(many["parallel"], 10);
    // Seed 1's episode 400 meets a near-tie of Q-values (2 ulp), which tract's plan for one row
    // and its plan for batches used to round apart, when a batch of one went to the former.
    let (alone, batched) = (run("1", "401", "1"), run("7", "401", "1"));
    for key in ["mean", "std", "min", "max", "env_steps"] {
        assert_eq!(one[key], many[key], "{key} depends on --parallel");
        assert_eq!(alone[key], batched[key], "{key} depends on --parallel");
    }
    // Acrobot's returns: -1 per step, at most 500 steps.
    let (min, max) = (one["min"].as_f64().unwrap(), one["max"].as_f64().unwrap());
    assert!(-500.0 <= min && min <= max && max <= 0.0, "{one}");
    assert!(one["steps_per_second"].as_f64().unwrap() > 0.0);
    // The noise the policy's metadata declares is the default; --noise overrides it.
    assert_eq!(one["noise"], "observation:normal:0.01:1");
    let clean = ctdg(&["eval", D3QN, "--episodes", "4", "--noise", "none", "--json"]);
    assert_eq!(serde_json::from_slice::<serde_json::Value>(&clean.stdout).unwrap()["noise"], "none");
}

#[test]
fn eval_offline_scores_a_policy_on_logged_actions() {
    let out = ctdg(&["eval", D3QN, DEMO, "--json"]);
    assert!(out.status.success(), "{}", text(&out.stderr));
    let report: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(report["transitions"], 2000);
    let agreement = report["agreement"].as_f64().unwrap();
    assert!((0.0..=1.0).contains(&agreement));
    // Logged actions of a uniform behaviour policy: each near a third.
    let logged: Vec<f64> = serde_json::from_value(report["logged_action_mean"].clone()).unwrap();
    assert!(logged.iter().all(|p| (0.25..0.42).contains(p)), "{logged:?}");
    let policy: Vec<f64> = serde_json::from_value(report["policy_action_mean"].clone()).unwrap();
    assert!((policy.iter().sum::<f64>() - 1.0).abs() < 1e-9);
    assert!(report["mean_max_q"].as_f64().unwrap() >= report["mean_logged_q"].as_f64().unwrap());
}

/// Offline evaluation holds the logged transitions to the dataset's spec as `augment` does:
/// an action outside the space would otherwise score as a NaN Q-value.
#[test]
fn eval_offline_refuses_a_transition_outside_the_dataset_spec() {
    let dir = tempfile::tempdir().unwrap();
    let input = dir.path().join("bad_action.mcap");
    write_edited(&input, 20, |i, t| {
        if i == 7 {
            t.discrete_action = 3;
        }
    });
    refused(&["eval", D3QN, input.to_str().unwrap()], "observed transition 7: `discrete_action` 3 is outside discrete:3", dir.path());
    // An index twice, as augment refuses it.
    let input = dir.path().join("repeated.mcap");
    write_laid_out(&input, (0..8).chain(7..19), transitions_channel);
    refused(&["eval", D3QN, input.to_str().unwrap()], "observed transition 7: a second transition has this index", dir.path());
    // A reward no policy learns from, as augment refuses it.
    let input = dir.path().join("inf_reward.mcap");
    write_edited(&input, 20, |i, t| {
        if i == 9 {
            t.reward = f32::INFINITY;
        }
    });
    let out = dir.path().join("out.mcap");
    refused(&["eval", D3QN, input.to_str().unwrap()], "observed transition 9: `reward` is the non-finite value inf", dir.path());
    refused(
        &["augment", MODEL, input.to_str().unwrap(), "-o", out.to_str().unwrap(), "--backend", "dense"],
        "observed transition 9: `reward` is the non-finite value inf",
        dir.path(),
    );
}

/// Offline evaluation holds an augmented dataset's counterfactuals to its record too, as
/// python_train's reader holds them, though it scores the observed transitions alone.
#[test]
fn eval_offline_holds_the_counterfactuals_to_the_dataset_spec() {
    type Edit = dyn Fn(u64, &mut proto::Transition);
    let dir = tempfile::tempdir().unwrap();
    // 20 observed transitions, and counterfactuals of the first 10 (the next action), each
    // changed by `edit` (its index, it).
    let augmented = |name: &str, edit: &Edit| {
        let path = dir.path().join(name);
        write_laid_out(&path, 0..20, |w| {
            let schema = transitions_schema(w);
            let channel = w.add_channel(schema, "/ctdg/counterfactuals", "protobuf", &BTreeMap::new()).unwrap();
            for i in 0..10 {
                let mut t = contract_transition(&ACROBOT, i, &|i| (i as f32 * 0.1).sin());
                t.discrete_action = (t.discrete_action + 1) % 3;
                t.origin = proto::Origin::Counterfactual as i32;
                t.source_index = i;
                t.generator = "s-ctdg".into();
                edit(i, &mut t);
                write_transition(w, channel, &t);
            }
            transitions_channel(w)
        });
        path
    };
    let good = augmented("good.mcap", &|_, _| {});
    let out = ctdg(&["eval", D3QN, good.to_str().unwrap(), "--json"]);
    assert!(out.status.success(), "{}", text(&out.stderr));
    let report: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(report["transitions"], 20);
    let cases: [(&str, &Edit, &str); 5] = [
        ("source.mcap", &|i, t| t.source_index += u64::from(i == 3) * 17, "counterfactual 3: `source_index` 20 names no observed transition; the file has 20"),
        ("nan.mcap", &|i, t| if i == 4 { t.state[0] = f32::NAN }, "counterfactual 4: `state` holds the non-finite value NaN"),
        ("action.mcap", &|i, t| if i == 5 { t.discrete_action = 3 }, "counterfactual 5: `discrete_action` 3 is outside discrete:3"),
        ("index.mcap", &|i, t| if i == 6 { t.index = 5 }, "counterfactual 5: a second counterfactual has this index"),
        ("frame.mcap", &|i, t| if i == 7 { t.next_frame.pop(); }, "counterfactual 7: `next_frame` has 5 floats, state_dim is 6"),
    ];
    for (name, edit, needle) in cases {
        refused(&["eval", D3QN, augmented(name, edit).to_str().unwrap()], needle, dir.path());
    }
}

/// Finite states far outside the data give the policy infinite or NaN Q-values: no action
/// follows from them (an argmax over NaN would report the first action), so eval stops there.
#[test]
fn eval_offline_refuses_a_policy_output_that_is_not_finite() {
    let dir = tempfile::tempdir().unwrap();
    let input = dir.path().join("huge.mcap");
    write_edited(&input, 20, |i, t| {
        if i >= 12 {
            t.state.iter_mut().for_each(|v| *v = 3e38);
        }
    });
    for backend in ["dense", "tract"] {
        refused(
            &["eval", D3QN, input.to_str().unwrap(), "--backend", backend],
            "observed transition 12: the policy's output `q_values` is the non-finite value",
            dir.path(),
        );
    }
}

#[test]
fn eval_refuses_what_it_cannot_run() {
    let dir = tempfile::tempdir().unwrap();
    refused(&["eval", MODEL, "--env", "acrobot"], "not `policy`", dir.path());
    refused(&["eval", D3QN, "--env", "cartpole"], "unknown environment `cartpole`", dir.path());
    refused(&["eval", D3QN, "--env", "diabetes"], "the Diabetes-Daniel2013 environment observes 3 floats", dir.path());
    let out = ctdg(&["eval", D3QN, "--env", "diabetes"]);
    assert!(!text(&out.stderr).contains("Some("), "Rust debug text in a message: {}", text(&out.stderr));
    refused(&["eval", D3QN, "--noise", "process:normal:0:1"], "this evaluator adds observation noise only", dir.path());
    refused(&["eval", D3QN, "--noise", "observation:laplace:0:1"], "this evaluator adds observation noise only", dir.path());
    refused(&["eval", D3QN, "--noise", "observation:normal:0:-1"], "MEAN and STD must be finite numbers, STD >= 0", dir.path());
    refused(&["eval", D3QN, "--episodes", "0"], "0 is outside 1..=10000000", dir.path());
    let old_opset = model_of_opset(dir.path(), D3QN, 13);
    refused(&["eval", old_opset.to_str().unwrap(), "--episodes", "1"], "opset 13: the contract's models are opset 17 or later", dir.path());
    fs::remove_file(&old_opset).unwrap();
    // Offline, the rollouts' flags would be ignored: they are refused.
    refused(&["eval", D3QN, DEMO, "--episodes", "7"], "the argument '[DATA]' cannot be used with '--episodes <EPISODES>'", dir.path());
    refused(&["eval", D3QN, DEMO, "--env", "acrobot"], "cannot be used with '--env <ENV>'", dir.path());
}

#[test]
fn a_full_disk_is_reported_and_leaves_nothing() {
    // A 200 KiB tmpfs: the demo's output (about 0.7 MB) cannot fit. Mounting needs root, so a
    // 200 KiB file-size limit fails the same writes too (EFBIG in place of ENOSPC, through the
    // same error path, SIGXFSZ left at its default), so that the test never passes without a
    // failed write.
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("out.mcap");
    let args = ["augment", MODEL, DEMO, "-o", out.to_str().unwrap(), "--backend", "tract"];
    let mount = Command::new("mount").args(["-t", "tmpfs", "-o", "size=200k", "tmpfs", dir.path().to_str().unwrap()]).output();
    let mut runs = Vec::new();
    if mount.as_ref().is_ok_and(|m| m.status.success()) {
        let run = ctdg(&args);
        let left = listing(dir.path());
        Command::new("umount").arg(dir.path()).status().unwrap();
        runs.push((run, left, "No space left on device"));
    }
    let run = ctdg_with_file_limit(&args, 200 << 10);
    runs.push((run, listing(dir.path()), "File too large"));
    for (run, left, expected) in runs {
        assert_eq!(run.status.code(), Some(1), "{}", text(&run.stderr));
        assert!(text(&run.stderr).contains(expected), "{}", text(&run.stderr));
        assert!(left.is_empty(), "left behind: {left:?}");
    }
}

/// The binary as a `Command`, `resource` limited to `bytes` in it (`setrlimit` before exec).
/// Under `RLIMIT_FSIZE`, SIGXFSZ is left at its default, which ends the process: the binary
/// must ignore it itself, so that a write past the limit fails with EFBIG as a full disk does.
fn binary_limited(resource: libc::__rlimit_resource_t, bytes: u64) -> Command {
    use std::os::unix::process::CommandExt;
    let limit = libc::rlimit { rlim_cur: bytes, rlim_max: bytes };
    let mut command = Command::new(env!("CARGO_BIN_EXE_ctdg-infer"));
    // SAFETY: setrlimit and signal are async-signal-safe and touch nothing of the parent.
    unsafe {
        command.pre_exec(move || {
            let default = resource != libc::RLIMIT_FSIZE || libc::signal(libc::SIGXFSZ, libc::SIG_DFL) != libc::SIG_ERR;
            if libc::setrlimit(resource, &limit) == 0 && default {
                Ok(())
            } else {
                Err(std::io::Error::last_os_error())
            }
        });
    }
    command
}

/// Runs the binary unable to write files past `bytes`.
fn ctdg_with_file_limit(args: &[&str], bytes: u64) -> Output {
    binary_limited(libc::RLIMIT_FSIZE, bytes).args(args).output().expect("the binary runs")
}

// ---------------------------------------------------------------------------------------------
// Hostile input: damaged files, hostile arguments, signals. Nothing may panic, abort, allocate
// beyond what the input can hold, leave a file behind, or alter an input.

/// A stream that does not start as MCAP is refused from its first bytes, not copied whole into
/// a temporary file first (`/dev/zero` would fill its directory): under a file-size limit of
/// 1 MiB, a copy would fail on the limit instead.
#[test]
fn a_stream_that_is_not_mcap_is_refused_from_its_first_bytes() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("out.mcap");
    for args in [vec!["inspect", "/dev/zero"], vec!["augment", MODEL, "/dev/zero", "-o", out.to_str().unwrap()]] {
        let run = ctdg_with_file_limit(&args, 1 << 20);
        let stderr = text(&run.stderr);
        assert_eq!(run.status.code(), Some(1), "{stderr}");
        assert!(stderr.contains("/dev/zero: not"), "{stderr}");
    }
    assert_eq!(listing(dir.path()), Vec::<PathBuf>::new());
}

/// A stop requested from another thread (the Python module's Ctrl-C) ends augment and both
/// kinds of eval at their next batch, with `Error::Stopped` and nothing written.
#[test]
fn a_requested_stop_ends_the_run_and_writes_nothing() {
    use ctdg_infer::{augment, backend::BackendChoice, eval, policy::Policy, stop::Stop, Error};
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("out.mcap");
    let stop = Stop::default();
    stop.request();
    let options = augment::AugmentOptions { stop: stop.clone(), ..augment::AugmentOptions::new(out.clone()) };
    let mut job = augment::Job::open(&repo(MODEL), &repo(DEMO), BackendChoice::Dense, &Default::default(), &options).unwrap();
    assert!(matches!(augment::augment(&job.dataset, &mut job.model, &options), Err(Error::Stopped)));
    assert_eq!(listing(dir.path()), Vec::<PathBuf>::new());
    let mut policy = Policy::load(&repo(D3QN)).unwrap();
    let online = eval::Online { env: None, parallel: 8, episodes: 100, seed: 0, noise: None, stop: stop.clone() };
    assert!(matches!(eval::evaluate(&mut policy, None, &online), Err(Error::Stopped)));
    assert!(matches!(eval::evaluate(&mut policy, Some(&repo(DEMO)), &online), Err(Error::Stopped)));
    // Not requested, the same runs complete.
    let online = eval::Online { stop: Stop::default(), ..online };
    assert!(eval::evaluate(&mut policy, None, &online).is_ok());
}

/// A full standard output is named as such, not taken for the output file's disk: the
/// output, committed before the summary line, is whole.
#[test]
fn a_full_standard_output_is_named() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("out.mcap");
    let full = fs::OpenOptions::new().write(true).open("/dev/full").unwrap();
    let run = Command::new(env!("CARGO_BIN_EXE_ctdg-infer"))
        .args(["augment", MODEL, DEMO, "-o", out.to_str().unwrap(), "--backend", "dense"])
        .stdout(full)
        .output()
        .unwrap();
    let stderr = text(&run.stderr);
    assert_eq!(run.status.code(), Some(1), "{stderr}");
    assert!(stderr.contains("error: standard output: No space left on device"), "{stderr}");
    assert_eq!(messages(&out).len(), messages(&repo(DEMO)).len() + 3 * 2000);
}

/// A finished run of the binary under a memory limit.
struct Limited {
    code: Option<i32>,
    signal: Option<i32>,
    stdout: String,
    stderr: String,
}

impl Limited {
    /// Failed cleanly: an ordinary error exit (1, or clap's 2), no panic, no abort, and not
    /// for want of memory.
    fn refused(&self, needle: &str) {
        assert!(matches!(self.code, Some(1 | 2)), "exit {:?} signal {:?}:\n{}", self.code, self.signal, self.stderr);
        assert!(!self.stderr.contains("panicked") && !self.stderr.contains("out of memory"), "{}", self.stderr);
        assert!(self.stderr.contains(needle), "expected `{needle}` in:\n{}", self.stderr);
    }

    fn succeeded(&self) {
        assert_eq!(self.code, Some(0), "signal {:?}:\n{}", self.signal, self.stderr);
    }
}

/// The data memory (heap and private mappings, `RLIMIT_DATA`) a run of the binary may use.
/// A limit rather than a measure: a child's peak resident size as `wait4` reports it starts at
/// the spawning process's own, the test harness's, which other tests inflate. Past the limit
/// the binary's allocator reports "out of memory".
const DATA_LIMIT_MB: u64 = 128;

/// Runs the binary with `stdin` (or none) under `limit_mb` of data memory.
fn ctdg_limited(args: &[&str], stdin: Option<std::process::Stdio>, limit_mb: u64) -> Limited {
    use std::io::Read;
    let mut child = binary_limited(libc::RLIMIT_DATA, limit_mb << 20)
        .args(args)
        .stdin(stdin.unwrap_or_else(std::process::Stdio::null))
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .expect("the binary runs");
    let drain = |mut pipe: Box<dyn Read + Send>| {
        std::thread::spawn(move || {
            let mut text = String::new();
            let _ = pipe.read_to_string(&mut text);
            text
        })
    };
    let (stdout, stderr) = (drain(Box::new(child.stdout.take().unwrap())), drain(Box::new(child.stderr.take().unwrap())));
    use std::os::unix::process::ExitStatusExt;
    let status = child.wait().unwrap();
    Limited { code: status.code(), signal: status.signal(), stdout: stdout.join().unwrap(), stderr: stderr.join().unwrap() }
}

/// A copy of `bytes` with `patch` written at `at`.
fn patched(bytes: &[u8], at: usize, patch: &[u8]) -> Vec<u8> {
    let mut out = bytes.to_vec();
    out[at..at + patch.len()].copy_from_slice(patch);
    out
}

#[test]
fn damaged_datasets_are_refused_without_a_crash_or_a_large_allocation() {
    let dir = tempfile::tempdir().unwrap();
    let demo = fs::read(repo(DEMO)).unwrap();
    // A byte flip inside a record length (the issue's reproducer), and the header record's
    // length set to 0x25000000: both once crashed or cost hundreds of MB.
    let flipped = dir.path().join("flipped.mcap");
    fs::write(&flipped, patched(&demo, 152373, &[0x33])).unwrap();
    let long_header = dir.path().join("long-header.mcap");
    fs::write(&long_header, patched(&demo, 9, &0x2500_0000u64.to_le_bytes())).unwrap();
    let out = dir.path().join("out.mcap");
    for input in [&flipped, &long_header] {
        let path = input.to_str().unwrap();
        let before = listing(dir.path());
        for args in [
            vec!["augment", MODEL, path, "-o", out.to_str().unwrap(), "--backend", "tract"],
            vec!["inspect", path],
            vec!["eval", D3QN, path],
        ] {
            ctdg_limited(&args, None, DATA_LIMIT_MB).refused("MCAP");
            assert_eq!(listing(dir.path()), before, "{args:?} left files behind");
        }
    }
    assert_eq!(fs::read(repo(DEMO)).unwrap(), demo);
}

/// An engine that runs another and keeps the most rows it was given at once.
struct Widest {
    inner: Box<dyn ctdg_infer::backend::Engine>,
    rows: std::sync::Arc<std::sync::atomic::AtomicUsize>,
}

impl ctdg_infer::backend::Engine for Widest {
    fn name(&self) -> &'static str {
        self.inner.name()
    }
    fn run(&mut self, inputs: &[ctdg_infer::backend::Input<'_>], outputs: &mut [ctdg_infer::backend::Output]) -> ctdg_infer::Result<()> {
        self.rows.fetch_max(inputs[0].shape[0], std::sync::atomic::Ordering::Relaxed);
        self.inner.run(inputs, outputs)
    }
}

#[test]
fn a_model_whose_constant_disagrees_with_its_shape_is_refused_by_every_command() {
    let dir = tempfile::tempdir().unwrap();
    // The first weight's dims [32, 12] become [33, 12]; its 384 floats stay.
    let mut bytes = fs::read(repo(D3QN)).unwrap();
    let at = bytes.windows(6).position(|w| w == b"\x08\x20\x08\x0c\x10\x01").expect("the dims of trunk.0.weight");
    bytes[at + 1] = 33;
    let model = dir.path().join("damaged.onnx");
    fs::write(&model, &bytes).unwrap();
    let m = model.to_str().unwrap();
    for args in [vec!["inspect", m], vec!["eval", m, "--episodes", "2"], vec!["bench", m, "--seconds", "0.01"]] {
        ctdg_limited(&args, None, DATA_LIMIT_MB).refused("declares the shape [33, 12] (396 values) and carries 384");
    }
}

#[test]
fn a_factor_above_the_batch_keeps_batches_and_memory_bounded() {
    use ctdg_infer::{augment, backend, dataset::Dataset, model, onnx};
    const BOX_MODEL: &str = "models/halfcheetah/s-ctdg.onnx";
    let dir = tempfile::tempdir().unwrap();
    let path = |name: &str| dir.path().join(name);
    let value = |i: u64| (i as f32 * 0.3).cos();
    write_dataset(&path("box.mcap"), &HALFCHEETAH, 5, value, true, Some(mcap::Compression::Lz4));
    write_contract_dataset(&path("five.mcap"), 5, value, true);
    write_contract_dataset(&path("two-hundred.mcap"), 200, value, true);
    // The widest batch and the rows of a run, and what it wrote.
    let run = |model: &str, input: &str, factor: u32, batch: usize, name: &str| {
        let dataset = Dataset::open(&path(input)).unwrap();
        let info = onnx::ModelInfo::read(&repo(model)).unwrap();
        let spec = info.spec().unwrap();
        let options = backend::BackendOptions { threads: Some(1), ..Default::default() };
        let inner = backend::open(backend::BackendChoice::Tract, &info, &options).unwrap().engine;
        let rows = std::sync::Arc::new(std::sync::atomic::AtomicUsize::new(0));
        let engine = Box::new(Widest { inner, rows: rows.clone() });
        let mut model = model::CounterfactualModel::new(info, spec, engine).unwrap();
        let options = augment::AugmentOptions { factor, batch, ..augment::AugmentOptions::new(path(name)) };
        let report = augment::augment(&dataset, &mut model, &options).unwrap();
        assert_eq!(report.counterfactuals, dataset.transitions * u64::from(factor - 1));
        (rows.load(std::sync::atomic::Ordering::Relaxed), report.model_rows, transitions(&messages(&path(name)), "/ctdg/counterfactuals"))
    };
    // Split across batches or not, the same draws and (up to rounding) the same outcomes.
    let agree = |split: &[proto::Transition], whole: &[proto::Transition]| {
        assert_eq!(split.len(), whole.len());
        for (a, b) in split.iter().zip(whole) {
            assert_eq!((a.index, a.source_index, a.discrete_action, &a.action), (b.index, b.source_index, b.discrete_action, &b.action));
            for (x, y) in a.next_frame.iter().chain([&a.reward]).zip(b.next_frame.iter().chain([&b.reward])) {
                assert!((x - y).abs() <= 1e-5 * (1.0 + y.abs()), "{x} vs {y}");
            }
        }
    };
    // Box actions: a row per counterfactual, 1000 of each transition spanning batches. The
    // narrow run fills whole batches; the wide one is too short to, as its first slots grow
    // towards a batch and its last ones shrink (augment's `Pace`).
    let (narrow, narrow_rows, split) = run(BOX_MODEL, "box.mcap", 1001, 64, "box-narrow.mcap");
    let (wide, wide_rows, whole) = run(BOX_MODEL, "box.mcap", 1001, 4096, "box-wide.mcap");
    assert_eq!(narrow, 64, "a batch held more rows than --batch, or never a whole batch");
    assert!(wide <= 4096, "a batch held {wide} rows, more than --batch");
    assert_eq!((narrow_rows, wide_rows), (5000, 5000));
    agree(&split, &whole);
    // Discrete actions: where the rows bind (about 350 of them in batches of 64), whole batches
    // are reached; 1000 counterfactuals of a transition among 2 other actions share a few rows,
    // and as a slot holds at most 8 counterfactuals per row of a batch, they span slots.
    assert_eq!(run(MODEL, "two-hundred.mcap", 4, 64, "rows.mcap").0, 64, "a batch held more rows than --batch, or never a whole batch");
    let (narrow, narrow_rows, split) = run(MODEL, "five.mcap", 1001, 64, "narrow.mcap");
    let (wide, wide_rows, whole) = run(MODEL, "five.mcap", 1001, 4096, "wide.mcap");
    assert!(narrow <= 64 && wide <= 4096, "a batch held {narrow} or {wide} rows, more than --batch");
    assert!((10..500).contains(&narrow_rows) && (10..500).contains(&wide_rows), "{narrow_rows} and {wide_rows} model rows");
    agree(&split, &whole);
    // The binary: 40 000 counterfactuals of each transition (a batch of their rows needs
    // several times the limit) run in the memory of small batches, rows shared or not.
    for (model, input) in [(BOX_MODEL, "box.mcap"), (MODEL, "five.mcap")] {
        let (input, out) = (path(input), path("many.mcap"));
        let args = ["augment", model, input.to_str().unwrap(), "-o", out.to_str().unwrap(), "--factor", "40001", "--batch", "256", "--backend", "tract"];
        ctdg_limited(&args, None, DATA_LIMIT_MB).succeeded();
    }
    // A factor whose output no disk could hold is refused before anything is written.
    let demo_out = dir.path().join("huge.mcap");
    let huge = ctdg_limited(&["augment", MODEL, DEMO, "-o", demo_out.to_str().unwrap(), "--factor", "4294967295"], None, DATA_LIMIT_MB);
    huge.refused("choose a smaller factor");
    assert!(!demo_out.exists());
}

/// A process id that no process has now.
fn dead_pid() -> u32 {
    let mut child = Command::new("true").spawn().unwrap();
    child.wait().unwrap();
    child.id()
}

#[test]
fn signals_remove_the_partial_output_and_a_later_run_removes_stale_ones() {
    use std::os::unix::process::ExitStatusExt;
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("out.mcap");
    for signal in [libc::SIGINT, libc::SIGTERM, libc::SIGQUIT, libc::SIGUSR1] {
        // Long enough to be caught in the middle: 400 counterfactuals per observed transition,
        // 24 MB written over a few hundred milliseconds. No core file for SIGQUIT's default.
        let mut child = binary_limited(libc::RLIMIT_CORE, 0)
            .args(["augment", MODEL, DEMO, "-o", out.to_str().unwrap(), "--factor", "401", "--backend", "tract"])
            .stdout(std::process::Stdio::null())
            .stderr(std::process::Stdio::null())
            .spawn()
            .unwrap();
        let partial = dir.path().join(format!(".out.mcap.{}.partial", child.id()));
        let started = std::time::Instant::now();
        // Signalled once it has written something, not after a fixed delay, which a fast host
        // outruns: the run then has most of its output still to write.
        while fs::metadata(&partial).map_or(true, |m| m.len() == 0) {
            assert!(started.elapsed().as_secs() < 60, "no partial file was written");
            std::thread::sleep(std::time::Duration::from_millis(2));
        }
        // SAFETY: the child is ours and still running (it has not been waited for).
        unsafe { libc::kill(child.id() as libc::pid_t, signal) };
        let status = child.wait().unwrap();
        assert_eq!(status.signal(), Some(signal), "{status:?}");
        assert_eq!(listing(dir.path()), Vec::<PathBuf>::new(), "signal {signal} left files behind");
    }
    // SIGKILL leaves no chance to clean up: the next run for the same destination does.
    let stale = dir.path().join(format!(".out.mcap.{}.partial", dead_pid()));
    fs::write(&stale, b"half a file").unwrap();
    let other = dir.path().join(".other.mcap.1.partial");
    fs::write(&other, b"another destination's").unwrap();
    augment_ok(&[MODEL, DEMO, "-o", out.to_str().unwrap(), "--backend", "tract"]);
    assert_eq!(listing(dir.path()), vec![other, out.clone()]);
    // Inputs named as stale temporary files of the output are the user's: the run keeps them.
    let (data, model) = (dir.path().join(format!(".out.mcap.{}.partial", dead_pid())), dir.path().join(".out.mcap.1-1.partial"));
    fs::copy(repo(DEMO), &data).unwrap();
    fs::copy(repo(MODEL), &model).unwrap();
    augment_ok(&[model.to_str().unwrap(), data.to_str().unwrap(), "-o", out.to_str().unwrap(), "--backend", "tract"]);
    assert_eq!(fs::read(&data).unwrap(), fs::read(repo(DEMO)).unwrap());
    assert_eq!(fs::read(&model).unwrap(), fs::read(repo(MODEL)).unwrap());
}

#[test]
fn destinations_that_must_not_be_replaced_are_refused() {
    use std::os::unix::fs::{FileTypeExt, PermissionsExt};
    let dir = tempfile::tempdir().unwrap();
    let model = dir.path().join("model.onnx");
    fs::copy(repo(MODEL), &model).unwrap();
    let data = dir.path().join("data.mcap");
    fs::copy(repo(DEMO), &data).unwrap();
    let linked = dir.path().join("linked.mcap");
    fs::hard_link(&data, &linked).unwrap();
    let fifo = dir.path().join("fifo");
    let c = std::ffi::CString::new(fifo.to_str().unwrap()).unwrap();
    // SAFETY: a NUL-terminated path.
    assert_eq!(unsafe { libc::mkfifo(c.as_ptr(), 0o644) }, 0);
    let (m, d) = (model.to_str().unwrap(), data.to_str().unwrap());
    let (model_bytes, data_bytes) = (fs::read(&model).unwrap(), fs::read(&data).unwrap());
    for (output, needle) in [
        (m, "it is the input"),
        (linked.to_str().unwrap(), "it is the input"),
        ("/dev/null", "a character device"),
        (fifo.to_str().unwrap(), "a FIFO"),
        (dir.path().to_str().unwrap(), "a directory"),
    ] {
        refused(&["augment", m, d, "-o", output, "--backend", "tract"], needle, dir.path());
    }
    assert_eq!((fs::read(&model).unwrap(), fs::read(&data).unwrap()), (model_bytes, data_bytes));
    assert!(fs::metadata("/dev/null").unwrap().file_type().is_char_device());
    assert!(fs::metadata(&fifo).unwrap().file_type().is_fifo());
    // A missing directory is named as the user gave it, not by a hidden temporary name.
    let missing = dir.path().join("no/such/dir/out.mcap");
    let run = ctdg(&["augment", m, d, "-o", missing.to_str().unwrap(), "--backend", "tract"]);
    let stderr = text(&run.stderr);
    assert!(!run.status.success());
    assert!(stderr.contains(missing.to_str().unwrap()) && stderr.contains("does not exist") && !stderr.contains("partial"), "{stderr}");
    // Replacing a file keeps its permissions; through a symbolic link, the link stays.
    let kept = dir.path().join("kept.mcap");
    fs::write(&kept, b"old").unwrap();
    fs::set_permissions(&kept, fs::Permissions::from_mode(0o600)).unwrap();
    let link = dir.path().join("link.mcap");
    std::os::unix::fs::symlink(&kept, &link).unwrap();
    augment_ok(&[m, d, "-o", link.to_str().unwrap(), "--backend", "tract"]);
    assert!(fs::symlink_metadata(&link).unwrap().file_type().is_symlink(), "the link was replaced");
    assert_eq!(fs::metadata(&kept).unwrap().permissions().mode() & 0o777, 0o600);
    check_augmented(&data, &kept, 4);
}

#[test]
fn a_piped_dataset_is_read_once_and_a_piped_model_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    let (piped, direct) = (dir.path().join("piped.mcap"), dir.path().join("direct.mcap"));
    let mut cats = Vec::new();
    let mut cat = |path: &str| {
        let mut cat = Command::new("cat").arg(repo(path)).stdout(std::process::Stdio::piped()).spawn().unwrap();
        let stdout = cat.stdout.take().unwrap();
        cats.push(cat);
        std::process::Stdio::from(stdout)
    };
    ctdg_limited(&["augment", MODEL, "/dev/stdin", "-o", piped.to_str().unwrap(), "--backend", "tract"], Some(cat(DEMO)), DATA_LIMIT_MB)
        .succeeded();
    augment_ok(&[MODEL, DEMO, "-o", direct.to_str().unwrap(), "--backend", "tract"]);
    assert_eq!(fs::read(&piped).unwrap(), fs::read(&direct).unwrap(), "a piped input gave another output");
    let inspected = ctdg_limited(&["inspect", "/dev/stdin"], Some(cat(DEMO)), DATA_LIMIT_MB);
    inspected.succeeded();
    assert!(inspected.stdout.contains("2000"), "{}", inspected.stdout);
    ctdg_limited(&["augment", "/dev/stdin", DEMO, "-o", piped.to_str().unwrap()], Some(cat(MODEL)), DATA_LIMIT_MB)
        .refused("not a regular file");
    // `inspect` says why a piped model cannot be read, not that it is neither kind of file.
    let inspected = ctdg_limited(&["inspect", "/dev/stdin"], Some(cat(MODEL)), DATA_LIMIT_MB);
    inspected.refused("not a regular file: a model is read by path");
    assert!(!inspected.stderr.contains("neither"), "{}", inspected.stderr);
    // A temporary copy that cannot be written (here past a 100 KiB file-size limit) is the
    // temporary folder's failure, named as such, not the input's.
    let spooled = binary_limited(libc::RLIMIT_FSIZE, 100 << 10)
        .args(["augment", MODEL, "/dev/stdin", "-o", piped.to_str().unwrap()])
        .stdin(cat(DEMO))
        .output()
        .unwrap();
    let stderr = text(&spooled.stderr);
    assert_eq!(spooled.status.code(), Some(1), "{stderr}");
    assert!(stderr.contains("the temporary copy of the streamed input /dev/stdin: File too large"), "{stderr}");
    for mut cat in cats {
        cat.wait().unwrap();
    }
    // A directory given as the dataset, with no -o to name the output, is called one.
    refused(&["augment", MODEL, dir.path().to_str().unwrap()], "is a directory, not a dataset file", dir.path());
}

#[test]
fn a_closed_standard_output_ends_the_run_quietly() {
    use std::os::fd::FromRawFd;
    let mut fds = [0; 2];
    // SAFETY: `fds` has room for both ends; the read end is closed at once, so every write to
    // the other fails with EPIPE.
    let write_end = unsafe {
        assert_eq!(libc::pipe(fds.as_mut_ptr()), 0);
        libc::close(fds[0]);
        std::os::fd::OwnedFd::from_raw_fd(fds[1])
    };
    let out = Command::new(env!("CARGO_BIN_EXE_ctdg-infer"))
        .args(["inspect", DEMO])
        .stdout(std::process::Stdio::from(write_end))
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(0), "{}", text(&out.stderr));
    assert_eq!(text(&out.stderr), "");
}

#[test]
fn hostile_arguments_are_refused_while_parsing() {
    for args in [
        &["bench", MODEL, "--batch", "0"][..],
        &["bench", MODEL, "--batch", "1,0"],
        &["bench", MODEL, "--batch", "100000000"],
        &["bench", MODEL, "--seconds", "nan"],
        &["bench", MODEL, "--seconds=-1"],
        &["bench", MODEL, "--seconds", "inf"],
        &["bench", MODEL, "--threads", "0"],
        &["augment", MODEL, DEMO, "--batch", "0"],
        &["augment", MODEL, DEMO, "--batch", "18446744073709551615"],
        &["augment", MODEL, DEMO, "--factor", "0"],
        &["augment", MODEL, DEMO, "--threads", "100000"],
        &["eval", D3QN, "--episodes", "1000000000000"],
        &["eval", D3QN, "--parallel", "0"],
        &["eval", D3QN, "--parallel", "1000000000"],
    ] {
        let run = ctdg_limited(args, None, DATA_LIMIT_MB);
        assert_eq!(run.code, Some(2), "{args:?}: {:?}\n{}", run.code, run.stderr);
        assert!(run.stderr.contains("outside") || run.stderr.contains("not a number"), "{args:?}: {}", run.stderr);
    }
}

/// A deterministic stream of damaged copies of `bytes`: byte flips, truncations, length fields
/// of records and chunks set huge, chunk CRCs broken, and huge 32- and 64-bit values at random
/// places (string lengths, counts).
fn mutants(bytes: &[u8], count: usize, seed: u64) -> impl Iterator<Item = (String, Vec<u8>)> + '_ {
    // The top-level records: (offset of the opcode, body length).
    let mut records = Vec::new();
    let mut at = 8;
    while at + 9 <= bytes.len() {
        let len = u64::from_le_bytes(bytes[at + 1..at + 9].try_into().unwrap()) as usize;
        records.push((at, len));
        at = at.saturating_add(9).saturating_add(len);
    }
    let chunks: Vec<usize> = records.iter().filter(|(at, _)| bytes[*at] == 0x06).map(|(at, _)| at + 9).collect();
    (0..count).map(move |k| {
        let mut rng = ctdg_infer::rng::Rng::keyed(seed, k as u64);
        let mut pick = |n: usize| (rng.next_u64() % n.max(1) as u64) as usize;
        let huge = [1u64 << 28, 1 << 31, u32::MAX as u64, 1 << 40, 1 << 62, u64::MAX, bytes.len() as u64 + 1][pick(7)];
        let mut out = bytes.to_vec();
        let what = match pick(7) {
            0 | 1 => {
                let i = pick(out.len());
                out[i] ^= 1 + pick(255) as u8;
                format!("byte {i} flipped")
            }
            2 => {
                let len = pick(out.len());
                out.truncate(len);
                format!("truncated to {len}")
            }
            3 => {
                let (at, _) = records[pick(records.len())];
                out[at + 1..at + 9].copy_from_slice(&huge.to_le_bytes());
                format!("record at {at}: length {huge}")
            }
            4 if !chunks.is_empty() => {
                // Uncompressed size, CRC, or compressed size of a chunk.
                let body = chunks[pick(chunks.len())];
                let compression = u32::from_le_bytes(out[body + 28..body + 32].try_into().unwrap()) as usize;
                match pick(3) {
                    0 => out[body + 16..body + 24].copy_from_slice(&huge.to_le_bytes()),
                    1 => out[body + 24] ^= 0x5a,
                    _ => out[body + 32 + compression..body + 40 + compression].copy_from_slice(&huge.to_le_bytes()),
                }
                format!("chunk at {body}: header damaged")
            }
            5 => {
                let i = pick(out.len().saturating_sub(4));
                out[i..i + 4].copy_from_slice(&(huge as u32 | 0x1000_0000).to_le_bytes());
                format!("u32 at {i} set huge")
            }
            _ => {
                let i = pick(out.len().saturating_sub(8));
                out[i..i + 8].copy_from_slice(&huge.to_le_bytes());
                format!("u64 at {i} set {huge}")
            }
        };
        (what, out)
    })
}

/// How many mutants of each file the test tries (more with CTDG_MUTANTS, as
/// `scripts/mutate.sh` sets it).
fn mutant_count(default: usize) -> usize {
    std::env::var("CTDG_MUTANTS").ok().and_then(|n| n.parse().ok()).unwrap_or(default)
}

/// Outcomes of one campaign, by kind, for `docs/RELIABILITY.md`.
#[derive(Default, Debug)]
struct Tally {
    tried: usize,
    refused: usize,
    accepted: usize,
    failures: Vec<String>,
}

impl Tally {
    fn check(&self, what: &str) {
        eprintln!("{what}: {} mutants, {} refused with an error, {} accepted, {} failures", self.tried, self.refused, self.accepted, self.failures.len());
        assert!(self.failures.is_empty(), "{what}:\n{}", self.failures.join("\n"));
    }
}

/// Every damaged file is refused with an error or read in full; no read panics or allocates
/// more than a bound far below what a damaged length asks for; `augment` leaves its output
/// only when it succeeds.
#[test]
fn mutants_of_datasets_never_crash_allocate_beyond_the_file_or_leave_output() {
    use ctdg_infer::{augment, backend, dataset::Dataset, eval, inspect, model, onnx, policy::Policy};
    const BOUND: usize = 64 << 20;
    let dir = tempfile::tempdir().unwrap();
    let rich = |name: &str, compression| {
        let path = dir.path().join(name);
        write_dataset(&path, &ACROBOT, 120, |i| (i as f32 * 0.2).sin(), true, compression);
        fs::read(path).unwrap()
    };
    let files = [
        ("demo", fs::read(repo(DEMO)).unwrap()),
        ("lz4", rich("lz4.mcap", Some(mcap::Compression::Lz4))),
        ("zstd", rich("zstd.mcap", Some(mcap::Compression::Zstd))),
        ("uncompressed", rich("none.mcap", None)),
    ];
    let info = onnx::ModelInfo::read(&repo(MODEL)).unwrap();
    let spec = info.spec().unwrap();
    let options = backend::BackendOptions { threads: Some(1), ..Default::default() };
    let engine = backend::open(backend::BackendChoice::Tract, &info, &options).unwrap().engine;
    let mut generator = model::CounterfactualModel::new(info, spec, engine).unwrap();
    let mut policy = Policy::load(&repo(D3QN)).unwrap();
    let (input, output) = (dir.path().join("mutant.mcap"), dir.path().join("out.mcap"));
    let mut tally = Tally::default();
    for (name, bytes) in &files {
        for (what, mutant) in mutants(bytes, mutant_count(600), name.len() as u64) {
            fs::write(&input, &mutant).unwrap();
            LARGEST.store(0, std::sync::atomic::Ordering::Relaxed);
            let outcome = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
                let _ = inspect::inspect(&input);
                let dataset = Dataset::open(&input)?;
                let _ = eval::offline(&mut policy, &dataset, 512, &Default::default());
                let options = augment::AugmentOptions { factor: 2, ..augment::AugmentOptions::new(output.clone()) };
                augment::augment(&dataset, &mut generator, &options).map(drop)
            }));
            tally.tried += 1;
            let largest = LARGEST.load(std::sync::atomic::Ordering::Relaxed);
            let left = listing(dir.path()).into_iter().filter(|p| p.file_name().unwrap().to_string_lossy().contains("out.mcap")).count();
            let failure = match outcome {
                Err(_) => Some("panicked".to_string()),
                Ok(Ok(())) if left != 1 => Some(format!("succeeded with {left} outputs")),
                Ok(Ok(())) => {
                    tally.accepted += 1;
                    fs::remove_file(&output).unwrap();
                    None
                }
                Ok(Err(_)) if left != 0 => Some("failed and left a file".into()),
                Ok(Err(_)) => {
                    tally.refused += 1;
                    None
                }
            };
            let failure = failure.or_else(|| (largest > BOUND).then(|| format!("allocated {largest} bytes at once")));
            if let Some(f) = failure {
                tally.failures.push(format!("{name}, {what}: {f}"));
            }
        }
    }
    tally.check("datasets");
}

/// Damaged models are refused with an error by `inspect`, `Policy::load` and `augment`; none
/// panics or allocates more than the file could describe.
#[test]
fn mutants_of_models_never_crash() {
    use ctdg_infer::{augment, backend, dataset::Dataset, inspect, model, onnx, policy::Policy};
    const BOUND: usize = 64 << 20;
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("data.mcap");
    write_contract_dataset(&data, 20, |i| (i as f32 * 0.2).sin(), true);
    let dataset = Dataset::open(&data).unwrap();
    let (input, output) = (dir.path().join("mutant.onnx"), dir.path().join("out.mcap"));
    let mut tally = Tally::default();
    for (k, name) in [MODEL, D3QN, "models/acrobot/wre-ctdg.onnx"].into_iter().enumerate() {
        let bytes = fs::read(repo(name)).unwrap();
        for (what, mutant) in mutants(&bytes, mutant_count(150), 100 + k as u64) {
            fs::write(&input, &mutant).unwrap();
            LARGEST.store(0, std::sync::atomic::Ordering::Relaxed);
            let outcome = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
                let _ = inspect::inspect(&input);
                let _ = Policy::load(&input);
                let info = onnx::ModelInfo::read(&input)?;
                let spec = info.spec()?;
                let options = backend::BackendOptions { threads: Some(1), ..Default::default() };
                let (mut generator, _) = model::CounterfactualModel::open(info, spec, backend::BackendChoice::Tract, &options)?;
                let options = augment::AugmentOptions { factor: 2, ..augment::AugmentOptions::new(output.clone()) };
                augment::augment(&dataset, &mut generator, &options).map(drop)
            }));
            tally.tried += 1;
            let largest = LARGEST.load(std::sync::atomic::Ordering::Relaxed);
            match outcome {
                Err(_) => tally.failures.push(format!("{name}, {what}: panicked")),
                Ok(Ok(())) => {
                    tally.accepted += 1;
                    fs::remove_file(&output).unwrap();
                }
                Ok(Err(_)) => tally.refused += 1,
            }
            if largest > BOUND {
                tally.failures.push(format!("{name}, {what}: allocated {largest} bytes at once"));
            }
            if output.exists() {
                tally.failures.push(format!("{name}, {what}: left {}", output.display()));
                fs::remove_file(&output).unwrap();
            }
        }
    }
    tally.check("models");
}

/// A sample of the mutants through the real binary: an ordinary error exit or success, never a
/// panic, an abort, a signal or a want of memory under the limit, and no file left behind on
/// failure.
#[test]
fn mutants_through_the_binary_exit_cleanly() {
    let dir = tempfile::tempdir().unwrap();
    let demo = fs::read(repo(DEMO)).unwrap();
    let model = fs::read(repo(MODEL)).unwrap();
    let (data, onnx, out) = (dir.path().join("mutant.mcap"), dir.path().join("mutant.onnx"), dir.path().join("out.mcap"));
    let (d, m, o) = (data.to_str().unwrap(), onnx.to_str().unwrap(), out.to_str().unwrap());
    let mut tally = Tally::default();
    let runs = mutants(&demo, mutant_count(400) / 10, 7).map(|(what, bytes)| (what, bytes, true)).chain(
        mutants(&model, mutant_count(400) / 10, 8).map(|(what, bytes)| (what, bytes, false)),
    );
    for (what, bytes, is_data) in runs {
        fs::write(&data, if is_data { &bytes } else { &demo }).unwrap();
        fs::write(&onnx, if is_data { &model } else { &bytes }).unwrap();
        for args in [vec!["augment", m, d, "-o", o], vec!["inspect", if is_data { d } else { m }]] {
            let run = ctdg_limited(&args, None, DATA_LIMIT_MB);
            tally.tried += 1;
            let clean = matches!(run.code, Some(0 | 1)) && !run.stderr.contains("panicked") && !run.stderr.contains("out of memory");
            let left = listing(dir.path()).len() - 2;
            if !clean {
                tally.failures.push(format!("{what}, {}: exit {:?} signal {:?}: {}", args[0], run.code, run.signal, run.stderr));
            } else if run.code == Some(0) {
                tally.accepted += 1;
            } else if left != 0 {
                tally.failures.push(format!("{what}, {}: failed and left {left} file(s)", args[0]));
            } else {
                tally.refused += 1;
            }
            let _ = fs::remove_file(&out);
        }
    }
    tally.check("binary");
}

// Image states (contract §1.3): the shipped CPU-sized image S-CTDG on the image demo, and
// image datasets written here from the contract alone, frames encoded here with the png crate
// (other filter and compression settings than ctdg-infer's own encoder).

const IMAGE_MODEL: &str = "models/acrobot/s-ctdg-image.onnx";
const IMAGE_DEMO: &str = "models/acrobot/demo-images.mcap";

/// A PNG of 8-bit `pixels`, [H, W, C].
fn png_of(width: u32, height: u32, color: png::ColorType, pixels: &[u8]) -> Vec<u8> {
    let mut out = Vec::new();
    let mut encoder = png::Encoder::new(&mut out, width, height);
    encoder.set_color(color);
    encoder.set_depth(png::BitDepth::Eight);
    encoder.set_compression(png::Compression::Balanced);
    encoder.set_filter(png::Filter::Paeth);
    let mut writer = encoder.write_header().unwrap();
    writer.write_image_data(pixels).unwrap();
    writer.finish().unwrap();
    out
}

/// A 64x64 RGB frame whose pixels depend on `id`.
fn frame_png(id: u64) -> Vec<u8> {
    let pixels: Vec<u8> = (0..64u64).flat_map(|y| (0..64u64).flat_map(move |x| [(x * 4) as u8, (y * 4) as u8, (id * 9) as u8])).collect();
    png_of(64, 64, png::ColorType::Rgb, &pixels)
}

/// An Acrobot-shaped image dataset of `n` transitions, a stack of 2: frame 0, then per
/// transition i its new frame i + 1; transition i names frames [i - 1, i] (frame 0 twice at
/// the start) and i + 1. `frame(id, png)` may replace a frame's PNG or drop it (`None`).
/// `layout` says where the frames go.
fn write_image_dataset(path: &Path, n: u64, layout: FrameLayout, frame: impl Fn(u64, Vec<u8>) -> Option<Vec<u8>>) {
    let file = std::io::BufWriter::new(fs::File::create(path).unwrap());
    let mut w = mcap::WriteOptions::new().compression(None).create(file).unwrap();
    let record = [
        ("format_version", "1"), ("env", "Acrobot-v1"), ("state_kind", "image"), ("image_shape", "3,64,64"),
        ("stack_len", "2"), ("action_space", "discrete:3"), ("noise", "none"), ("dt", "0.2"),
    ];
    let metadata = record.iter().map(|(k, v)| (k.to_string(), v.to_string())).collect();
    w.write_metadata(&mcap::records::Metadata { name: "ctdg.dataset".into(), metadata }).unwrap();
    let images = w.add_schema("foxglove.CompressedImage", "protobuf", ctdg_infer::frames::FRAME_DESCRIPTORS).unwrap();
    let transitions = transitions_channel(&mut w);
    let frames_channel = |w: &mut FileWriter| w.add_channel(images, "/ctdg/frames", "protobuf", &BTreeMap::new()).unwrap();
    let frames = (layout != FrameLayout::ChannelLast).then(|| frames_channel(&mut w));
    let write_frame = |w: &mut FileWriter, channel_id: u16, id: u64| {
        if let Some(data) = frame(id, frame_png(id)) {
            let format = match layout {
                FrameLayout::Formatted(bad, format) if bad == id => format,
                _ => "png",
            };
            let image = ctdg_infer::frames::CompressedImage { data, format: format.into(), frame_id: id.to_string(), timestamp: None };
            let header = mcap::records::MessageHeader { channel_id, sequence: id as u32, log_time: id, publish_time: id };
            w.write_to_known_channel(&header, &image.encode_to_vec()).unwrap();
        }
    };
    match (layout, frames) {
        (FrameLayout::FramesFirst, Some(c)) => (0..=n).for_each(|id| write_frame(&mut w, c, id)),
        (_, Some(c)) => write_frame(&mut w, c, 0),
        (_, None) => {}
    }
    for i in 0..n {
        if let (FrameLayout::Interleaved | FrameLayout::Repeated(_) | FrameLayout::Formatted(..) | FrameLayout::OutcomeAhead(_), Some(c)) =
            (layout, frames)
        {
            write_frame(&mut w, c, i + 1);
        }
        let t = proto::Transition {
            index: i,
            step: i as u32,
            state_frames: vec![i.saturating_sub(1), i],
            next_frame_id: i + 1,
            discrete_action: (i % 3) as u32,
            reward: -1.0,
            counterfactuals: match layout {
                FrameLayout::OutcomeAhead(k) if k == i => {
                    vec![proto::Outcome { discrete_action: ((i + 1) % 3) as u32, next_frame_id: i + 2, ..Default::default() }]
                }
                _ => vec![],
            },
            ..Default::default()
        };
        let header = mcap::records::MessageHeader { channel_id: transitions, sequence: i as u32, log_time: i + 1, publish_time: i + 1 };
        w.write_to_known_channel(&header, &t.encode_to_vec()).unwrap();
    }
    match (layout, frames) {
        (FrameLayout::Repeated(id), Some(c)) => write_frame(&mut w, c, id),
        (FrameLayout::ChannelLast, None) => {
            let c = frames_channel(&mut w);
            (0..=n).for_each(|id| write_frame(&mut w, c, id));
        }
        _ => {}
    }
    w.finish().unwrap();
}

/// Where [`write_image_dataset`] writes the frames.
#[derive(Clone, Copy, PartialEq)]
enum FrameLayout {
    /// Each just before the first transition that names it.
    Interleaved,
    /// Every frame before the first transition.
    FramesFirst,
    /// Every frame after the last transition, on a channel declared after it.
    ChannelLast,
    /// Interleaved, and this frame written once more at the end.
    Repeated(u64),
    /// Interleaved, this frame's `format` this one.
    Formatted(u64, &'static str),
    /// Interleaved, and this transition records an outcome whose frame comes after it.
    OutcomeAhead(u64),
}

#[test]
fn augments_image_states_and_writes_each_frame_before_the_transition_naming_it() {
    let dir = tempfile::tempdir().unwrap();
    let third = dir.path().join("third.mcap");
    write_image_dataset(&third, 30, FrameLayout::Interleaved, |_, png| Some(png));
    for (input, observed) in [(repo(IMAGE_DEMO), 200), (third, 30)] {
        let output = dir.path().join("out.mcap");
        augment_ok(&[IMAGE_MODEL, input.to_str().unwrap(), "-o", output.to_str().unwrap(), "--backend", "tract", "--factor", "3"]);
        let (before, after) = (messages(&input), messages(&output));
        let kept: Vec<_> = after.iter().filter(|m| !m.topic.contains("counterfactual")).cloned().collect();
        assert_eq!(kept, before, "an input message was lost or changed");
        let mut generated = std::collections::HashSet::new();
        let mut counterfactuals = 0;
        for Msg { topic, data, .. } in &after {
            match topic.as_str() {
                "/ctdg/counterfactual_frames" => {
                    let image = ctdg_infer::frames::CompressedImage::decode(data.as_slice()).unwrap();
                    assert_eq!(image.format, "png");
                    let info = png::Decoder::new(std::io::Cursor::new(&image.data)).read_info().unwrap().info().clone();
                    assert_eq!((info.width, info.height, info.color_type, info.bit_depth), (64, 64, png::ColorType::Rgb, png::BitDepth::Eight));
                    generated.insert(image.id().unwrap());
                }
                "/ctdg/counterfactuals" => {
                    let t = proto::Transition::decode(data.as_slice()).unwrap();
                    assert!(generated.contains(&t.next_frame_id), "counterfactual {} names a frame not written before it", t.index);
                    assert!(t.next_frame_id >= 1 << 63 && t.state_frames.len() == 2 && t.state.is_empty());
                    counterfactuals += 1;
                }
                _ => {}
            }
        }
        assert_eq!((counterfactuals, generated.len()), (2 * observed, 2 * observed));
    }
}

#[test]
fn image_refusals_name_the_frame() {
    let dir = tempfile::tempdir().unwrap();
    let grey = png_of(64, 64, png::ColorType::Grayscale, &[0; 64 * 64]);
    let small = png_of(32, 64, png::ColorType::Rgb, &[0; 32 * 64 * 3]);
    let cases: [(u64, Option<Vec<u8>>, &str); 4] = [
        (5, None, "observed transition 4 names frame 5, which is not written before it (frames come before the transitions that name them"),
        (7, Some(small), "frame 7: 32x64 pixels of 3 channel(s); the dataset's image_shape is 3,64,64"),
        (9, Some(grey), "frame 9: 64x64 pixels of 1 channel(s)"),
        (3, Some(b"\x89PNG\r\n\x1a\n truncated".to_vec()), "frame 3: not a decodable PNG"),
    ];
    for (bad, replacement, needle) in cases {
        let input = dir.path().join(format!("bad-{bad}.mcap"));
        write_image_dataset(&input, 12, FrameLayout::Interleaved, |id, png| if id == bad { replacement.clone() } else { Some(png) });
        let output = dir.path().join("out.mcap");
        refused(&["augment", IMAGE_MODEL, input.to_str().unwrap(), "-o", output.to_str().unwrap(), "--backend", "tract"], needle, dir.path());
    }
}

#[test]
fn frames_decoded_ahead_in_parallel_meet_their_refusals_in_file_order() {
    // 600 frames: the reader decodes them 256 at a time on several threads, and a bad frame
    // past the first window is refused by its id as a sequential read would refuse it (factor
    // 1: the frames are read and checked all the same, without a model run).
    let dir = tempfile::tempdir().unwrap();
    let output = dir.path().join("out.mcap");
    let bad = b"\x89PNG\r\n\x1a\n truncated".to_vec();
    let input = dir.path().join("late-bad.mcap");
    write_image_dataset(&input, 600, FrameLayout::Interleaved, |id, png| Some(if id == 530 || id == 580 { bad.clone() } else { png }));
    refused(&["augment", IMAGE_MODEL, input.to_str().unwrap(), "-o", output.to_str().unwrap(), "--backend", "tract", "--factor", "1"], "frame 530: not a decodable PNG", dir.path());
    let input = dir.path().join("late-missing.mcap");
    write_image_dataset(&input, 600, FrameLayout::FramesFirst, |id, png| (id != 300).then_some(png));
    refused(&["augment", IMAGE_MODEL, input.to_str().unwrap(), "-o", output.to_str().unwrap(), "--backend", "tract", "--factor", "1"], "observed transition 299 names frame 300", dir.path());
}

#[test]
fn the_frame_cache_holds_by_default_what_the_transitions_reach_and_a_smaller_one_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    // 41 frames before the first transition, which names frames 0 and 1: a writer may put
    // every frame first (§1.3), and all 41 are then held.
    let input = dir.path().join("frames-first.mcap");
    write_image_dataset(&input, 40, FrameLayout::FramesFirst, |_, png| Some(png));
    let reach = ctdg_infer::dataset::Dataset::open(&input).unwrap().frame_reach.unwrap();
    assert_eq!((reach.frames, reach.reach, reach.furthest, reach.unwritten), (41, 41, Some((0, 0)), None));
    let output = dir.path().join("out.mcap");
    let args = |cache: &'static str| ["augment", IMAGE_MODEL, input.to_str().unwrap(), "-o", output.to_str().unwrap(), "--backend", "tract", "--frame-cache", cache];
    refused(
        &args("16"),
        "observed transition 0 names frame 0, which is among the last 41 frames written before it but not the last 16: \
         a frame cache of 41 or more reaches it, as one left unset does",
        dir.path(),
    );
    augment_ok(&args("41")[1..]);
    let with_41 = fs::read(&output).unwrap();
    augment_ok(&args("41")[1..7]);
    assert!(fs::read(&output).unwrap() == with_41, "the cache's size changes nothing written");
    // Each frame written just before the transition that first names it: three are held.
    let input = dir.path().join("interleaved.mcap");
    write_image_dataset(&input, 40, FrameLayout::Interleaved, |_, png| Some(png));
    let reach = ctdg_infer::dataset::Dataset::open(&input).unwrap().frame_reach.unwrap();
    assert_eq!((reach.frames, reach.reach, reach.furthest, reach.unwritten), (41, 3, Some((1, 0)), None));
}

#[test]
fn frames_that_break_the_contract_are_refused_before_the_work() {
    // A frame on a channel declared after the transitions naming it, a frame id written twice,
    // an outcome's frame after its transition: seen by the check of the file, and refused
    // before any output.
    let dir = tempfile::tempdir().unwrap();
    let output = dir.path().join("out.mcap");
    for (layout, needle, shown) in [
        (FrameLayout::ChannelLast, "observed transition 0 names frame 0, which is not written before it", "transition 0 names frame 0, not written before it"),
        (FrameLayout::Repeated(4), "frame 4 is written twice (a frame id names one frame, contract §1.3)", "frame 4 is written twice"),
        // A recorded outcome's frame, which augment does not read but python_train's trainers do.
        (FrameLayout::OutcomeAhead(3), "observed transition 3 names frame 5, which is not written before it", "transition 3 names frame 5, not written before it"),
    ] {
        let input = dir.path().join("bad.mcap");
        write_image_dataset(&input, 12, layout, |_, png| Some(png));
        refused(&["augment", IMAGE_MODEL, input.to_str().unwrap(), "-o", output.to_str().unwrap(), "--backend", "tract", "--frame-cache", "100"], needle, dir.path());
        let inspected = text(&ctdg(&["inspect", input.to_str().unwrap()]).stdout);
        assert!(inspected.contains(shown), "{inspected}");
        fs::remove_file(&input).unwrap();
    }
    // A frame of another format, on either frame channel and whatever the states, is no frame
    // of the contract's: every command that opens the file refuses it, as python_train's
    // reader does (test_frames.py).
    let input = dir.path().join("jpeg.mcap");
    write_image_dataset(&input, 12, FrameLayout::Formatted(5, "jpeg"), |_, png| Some(png));
    let needle = "frame `5` on `/ctdg/frames` has `format` `jpeg`; the contract's frames are `png` (§1.3)";
    refused(&["augment", IMAGE_MODEL, input.to_str().unwrap(), "-o", output.to_str().unwrap(), "--backend", "tract"], needle, dir.path());
    refused(&["inspect", input.to_str().unwrap()], needle, dir.path());
    // A numeric dataset's frame, of another format or no frame at all (a timestamp that does
    // not decode), which no command of a numeric dataset would otherwise read.
    let webp = ctdg_infer::frames::CompressedImage { data: frame_png(3), format: "webp".into(), frame_id: "3".into(), timestamp: None };
    for (name, message, needle) in [
        ("webp", webp.encode_to_vec(), "frame `3` on `/ctdg/counterfactual_frames` has `format` `webp`"),
        ("garbage", b"\x0a\x02\xff\xff".to_vec(), "a message on `/ctdg/counterfactual_frames` is not a foxglove.CompressedImage"),
        // Its PNG as a 64-bit value, which protobuf's Python parser would keep as an unknown field.
        ("wire-type", [b"\x11".as_slice(), &[0; 8]].concat(), "CompressedImage.data: invalid wire type: SixtyFourBit"),
    ] {
        let numeric = dir.path().join(format!("numeric-{name}.mcap"));
        write_laid_out(&numeric, 0..10, |w| {
            let images = w.add_schema("foxglove.CompressedImage", "protobuf", ctdg_infer::frames::FRAME_DESCRIPTORS).unwrap();
            let channel_id = w.add_channel(images, "/ctdg/counterfactual_frames", "protobuf", &BTreeMap::new()).unwrap();
            let header = mcap::records::MessageHeader { channel_id, sequence: 0, log_time: 0, publish_time: 0 };
            w.write_to_known_channel(&header, &message).unwrap();
            transitions_channel(w)
        });
        refused(&["eval", D3QN, numeric.to_str().unwrap()], needle, dir.path());
    }
}

/// The library holds a caller's options to the command line's bounds (the Python module passes
/// its arguments on): a frame cache past the bound is refused before anything is written.
#[test]
fn the_library_refuses_a_frame_cache_past_the_bound() {
    use ctdg_infer::augment::{augment, AugmentOptions, Job, MAX_FRAME_CACHE};
    let dir = tempfile::tempdir().unwrap();
    let options = AugmentOptions { frame_cache: Some(MAX_FRAME_CACHE + 1), ..AugmentOptions::new(dir.path().join("out.mcap")) };
    let dense = ctdg_infer::backend::BackendChoice::Dense;
    let mut job = Job::open(&repo(MODEL), &repo(DEMO), dense, &Default::default(), &options).unwrap();
    let err = augment(&job.dataset, &mut job.model, &options).expect_err("past the bound").to_string();
    assert!(err.contains(&format!("1 to {MAX_FRAME_CACHE} cached frames")), "{err}");
    assert!(listing(dir.path()).is_empty());
}
