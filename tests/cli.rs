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
/// command sets CTDG_REQUIRE_ORT=1 so that CI cannot skip them silently.
fn ort_or_skip(out: &Output) -> bool {
    let stderr = text(&out.stderr);
    if !out.status.success() && stderr.contains("no usable ONNX Runtime library") {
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

/// Every shipped counterfactual model: (model, golden file), S-CTDG and WRe-CTDG per env.
fn shipped_counterfactual_models() -> Vec<(PathBuf, PathBuf)> {
    let mut found = Vec::new();
    for env in ["acrobot", "halfcheetah", "ant", "diabetes"] {
        for framework in ["s-ctdg", "wre-ctdg"] {
            let dir = repo("models").join(env);
            found.push((dir.join(format!("{framework}.onnx")), dir.join(format!("{framework}.golden.json"))));
        }
    }
    found
}

#[test]
fn every_backend_matches_torch_on_every_shipped_model() {
    use ctdg_infer::backend::{self, BackendChoice, BackendOptions, Input};
    for (model, golden) in shipped_counterfactual_models() {
        let golden: Golden = serde_json::from_str(&fs::read_to_string(&golden).unwrap()).unwrap();
        let info = ctdg_infer::model::ModelInfo::read(&model).unwrap();
        let name = model.strip_prefix(repo("models")).unwrap().display().to_string();
        // Relative tolerances: 1e-4 on the CPU; 1e-3 on CUDA, whose matrix products may use TF32.
        let mut choices = vec![(BackendChoice::Tract, 1e-4)];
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

/// A dataset written from the contract alone with the mcap crate: lz4 chunks of a few KiB,
/// the `ctdg.dataset` record after the messages, a foreign channel, an attachment.
fn write_contract_dataset(path: &Path, n: u64, value: impl Fn(u64) -> f32, with_record: bool) {
    let file = std::io::BufWriter::new(fs::File::create(path).unwrap());
    let mut w = mcap::WriteOptions::new()
        .compression(Some(mcap::Compression::Lz4))
        .chunk_size(Some(4096))
        .profile("ros2")
        .create(file)
        .unwrap();
    let schema = w.add_schema("ctdg.Transition", "protobuf", ctdg_infer::dataset::TRANSITION_DESCRIPTORS).unwrap();
    let channel = w.add_channel(schema, "/ctdg/transitions", "protobuf", &BTreeMap::new()).unwrap();
    let json = w.add_schema("Note", "jsonschema", br#"{"type":"object"}"#).unwrap();
    let notes = w.add_channel(json, "/notes", "json", &BTreeMap::new()).unwrap();
    for i in 0..n {
        let t = proto::Transition {
            index: i,
            episode: i / 50,
            step: (i % 50) as u32,
            state: (0..12).map(|k| value(i) * ((k as f32 + 1.0) / 12.0)).collect(),
            next_frame: (0..6).map(|k| value(i + 1) * ((k as f32 + 1.0) / 6.0)).collect(),
            discrete_action: (i % 3) as u32,
            reward: -1.0,
            ..Default::default()
        };
        let header = mcap::records::MessageHeader {
            channel_id: channel,
            sequence: i as u32,
            log_time: i * 200_000_000,
            publish_time: i * 200_000_000 + 1,
        };
        w.write_to_known_channel(&header, &t.encode_to_vec()).unwrap();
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
        let record = [
            ("format_version", "1"),
            ("env", "Acrobot-v1"),
            ("state_kind", "numeric"),
            ("state_dim", "6"),
            ("stack_len", "2"),
            ("action_space", "discrete:3"),
            ("noise", "observation:normal:0.01:1.0"),
            ("dt", "0.2"),
        ];
        let metadata = record.iter().map(|(k, v)| (k.to_string(), v.to_string())).collect();
        w.write_metadata(&mcap::records::Metadata { name: "ctdg.dataset".into(), metadata }).unwrap();
    }
    w.write_metadata(&mcap::records::Metadata { name: "operator".into(), metadata: [("name".into(), "x".into())].into() })
        .unwrap();
    w.finish().unwrap();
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

/// A copy of the shipped model with a contract key overridden. Appending a field to a
/// protobuf message adds an entry: the later `metadata_props` entry wins.
fn model_with(dir: &Path, key: &str, value: &str) -> PathBuf {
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
    let entry = [field(0x0a, key.as_bytes()), field(0x12, value.as_bytes())].concat();
    let mut bytes = fs::read(repo(MODEL)).unwrap();
    bytes.extend(field(0x72, &entry)); // ModelProto.metadata_props = 14, length-delimited
    let path = dir.join(format!("{}.onnx", key.replace('.', "_")));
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
    let version = model_with(d, "ctdg.format_version", "2");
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
        (vec![version.to_str().unwrap(), DEMO], "contract version `2`"),
        (vec![MODEL, truncated.to_str().unwrap()], "truncated MCAP"),
        (vec![MODEL, cut_footer.to_str().unwrap()], "truncated MCAP"),
        (vec![MODEL, text_file.to_str().unwrap()], "not an MCAP file"),
        (vec![MODEL, MODEL], "not an MCAP file"),
        (vec![DEMO, DEMO], "not an ONNX model"),
        (vec![MODEL, no_record.to_str().unwrap()], "no `ctdg.dataset` metadata record"),
        (vec![MODEL, DEMO, "--factor", "0"], "--factor 0 is below 1"),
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
    let original = dir.path().join("original.mcap");
    fs::copy(repo(DEMO), &original).unwrap();
    refused(&["augment", MODEL, original.to_str().unwrap(), "-o", original.to_str().unwrap()], "is the input file", dir.path());
}

#[test]
fn non_finite_outputs_are_counted_and_nothing_is_written() {
    // tests/data/make_nan_model.py: one NaN per predicted row, in the last state dimension.
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("out.mcap");
    refused(
        &["augment", "tests/data/nan-model.onnx", DEMO, "-o", out.to_str().unwrap(), "--backend", "tract"],
        "the model produced 6000 non-finite output values (first at observed transition 0)",
        dir.path(),
    );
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
        "observed transition 16: its state holds the non-finite value NaN",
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
    let out = ctdg(&["inspect", MODEL, "--json"]);
    let report: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(report["contract"]["ctdg.kind"], "counterfactual");
    assert_eq!(report["inputs"][0]["shape"][0], "batch");
    let dir = tempfile::tempdir().unwrap();
    let junk = dir.path().join("junk.bin");
    fs::write(&junk, [0xffu8; 64]).unwrap();
    refused(&["inspect", junk.to_str().unwrap()], "neither an MCAP dataset nor an ONNX model", dir.path());
}

#[test]
fn auto_falls_back_to_tract_and_says_why() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("out.mcap");
    let o = out.to_str().unwrap();
    // No library at all.
    let run = ctdg(&["augment", MODEL, DEMO, "-o", o, "--ort-lib", "/nonexistent/libonnxruntime.so"]);
    assert!(run.status.success(), "{}", text(&run.stderr));
    let stderr = text(&run.stderr);
    assert!(stderr.contains("tract (CPU): ort-cuda unavailable: no usable ONNX Runtime library"), "{stderr}");
    assert!(text(&run.stdout).contains("backend tract"));
    // A CPU-only library (the `onnxruntime` wheel the test command installs).
    let run = ctdg(&["augment", MODEL, DEMO, "-o", o]);
    if ort_or_skip(&run) {
        let stderr = text(&run.stderr);
        let cuda_here = stderr.contains("backend: ort-cuda");
        assert!(cuda_here || stderr.contains("no CUDA execution provider in ONNX Runtime"), "{stderr}");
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
fn bench_reports_throughput_against_the_measured_ceiling() {
    let out = ctdg(&["bench", MODEL, "--backend", "tract", "--batch", "1,64", "--seconds", "0.2", "--json"]);
    assert!(out.status.success(), "{}", text(&out.stderr));
    let report: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let ceiling = report["ceiling"]["gflops"].as_f64().unwrap();
    assert!(ceiling > 0.1, "{report}");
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
        let share = r["share_of_ceiling"].as_f64().unwrap();
        assert!(share > 0.0 && share < 1.5, "{r}");
    }
    let table = ctdg(&["bench", MODEL, "--backend", "tract", "--batch", "8", "--seconds", "0.1"]);
    let stdout = text(&table.stdout);
    assert!(stdout.contains("GEMM ceiling:") && stdout.contains("share"), "{stdout}");
}

#[test]
fn bench_and_augment_run_the_dense_engine_on_dense_chains_only() {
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
    // The S-CTDG graph has four inputs: with `all` the dense engine is reported as skipped, and
    // asked for by name it is an error, with no output written.
    let out = ctdg(&["bench", MODEL, "--batch", "1", "--seconds", "0.05", "--json"]);
    assert!(out.status.success(), "{}", text(&out.stderr));
    let report: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let skipped = report["skipped"].to_string();
    assert!(skipped.contains("dense: backend dense: not a dense chain: the graph has 4 inputs"), "{skipped}");
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("out.mcap");
    let run = ctdg(&["augment", MODEL, DEMO, "-o", path.to_str().unwrap(), "--backend", "dense"]);
    assert!(!run.status.success());
    assert!(text(&run.stderr).contains("not a dense chain"), "{}", text(&run.stderr));
    assert!(!path.exists());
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

const D3QN: &str = "models/acrobot/d3qn.onnx";

#[derive(serde::Deserialize)]
struct PolicyGolden {
    inputs: BTreeMap<String, GoldenTensor>,
    outputs: BTreeMap<String, serde_json::Value>,
}

#[test]
fn the_policy_api_matches_torch_and_keeps_its_frame_stack() {
    use ctdg_infer::policy::{Action, FrameStack, Policy};
    let golden: PolicyGolden = serde_json::from_str(&fs::read_to_string(repo("models/acrobot/d3qn.golden.json")).unwrap()).unwrap();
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
    let mut stack = FrameStack::new(policy.spec());
    stack.reset(&states.data[..6]);
    stack.push(&states.data[6..12]);
    assert_eq!(stack.state(), &states.data[..12]);
    // Wrong inputs are refused, not run.
    assert!(policy.act(&[0.0; 5]).unwrap_err().to_string().contains("a state of this policy is 12 floats"));
    let err = Policy::load(&repo(MODEL)).err().expect("a counterfactual model is not a policy").to_string();
    assert!(err.contains("not `policy`"), "{err}");
}

/// Counts the allocations each thread makes, so a test can see that a call made none.
struct CountingAllocator;

thread_local! {
    static ALLOCATIONS: std::cell::Cell<u64> = const { std::cell::Cell::new(0) };
}

// SAFETY: every call is passed to the system allocator unchanged; the count is a plain
// thread-local that needs no allocation of its own.
unsafe impl std::alloc::GlobalAlloc for CountingAllocator {
    unsafe fn alloc(&self, layout: std::alloc::Layout) -> *mut u8 {
        let _ = ALLOCATIONS.try_with(|n| n.set(n.get() + 1));
        unsafe { std::alloc::System.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: std::alloc::Layout) {
        unsafe { std::alloc::System.dealloc(ptr, layout) }
    }
}

#[global_allocator]
static ALLOCATOR: CountingAllocator = CountingAllocator;

/// Both shipped policies: `act` runs on the dense engine, allocates nothing after its first
/// call, and agrees with tract's plan and with torch's golden outputs.
#[test]
fn act_makes_no_allocation_and_agrees_with_tract_and_torch() {
    use ctdg_infer::{
        backend::{BackendChoice, BackendOptions},
        policy::{Action, Policy},
    };
    let tract = BackendOptions { threads: Some(1), ..Default::default() };
    for (model, golden, output) in [
        (D3QN, "models/acrobot/d3qn.golden.json", "q_values"),
        ("models/halfcheetah/td3.onnx", "models/halfcheetah/td3.golden.json", "action"),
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
    let run = |parallel: &str| {
        let out = ctdg(&["eval", D3QN, "--env", "acrobot", "--episodes", "24", "--parallel", parallel, "--seed", "3", "--json"]);
        assert!(out.status.success(), "{}", text(&out.stderr));
        serde_json::from_slice::<serde_json::Value>(&out.stdout).unwrap()
    };
    let (one, many) = (run("1"), run("10"));
    assert_eq!(one["episodes"], 24);
    assert_eq!(many["parallel"], 10);
    for key in ["mean", "std", "min", "max", "env_steps"] {
        assert_eq!(one[key], many[key], "{key} depends on --parallel");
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

#[test]
fn eval_refuses_what_it_cannot_run() {
    let dir = tempfile::tempdir().unwrap();
    refused(&["eval", MODEL, "--env", "acrobot"], "not `policy`", dir.path());
    refused(&["eval", D3QN, "--env", "cartpole"], "unknown environment `cartpole`", dir.path());
    refused(&["eval", D3QN, "--env", "diabetes"], "the Diabetes-Daniel2013 environment observes 3 floats", dir.path());
    refused(&["eval", D3QN, "--noise", "process:normal:0:1"], "this evaluator adds `none` or `observation:normal:MEAN:STD`", dir.path());
    refused(&["eval", D3QN, "--episodes", "0"], "nothing to evaluate", dir.path());
}

#[test]
fn a_full_disk_is_reported_and_leaves_nothing() {
    // A 200 KiB tmpfs: the demo's output (about 0.7 MB) cannot fit. Mounting needs root, as
    // CI and the development machines have; elsewhere the test says so and stops.
    let dir = tempfile::tempdir().unwrap();
    let mount = Command::new("mount").args(["-t", "tmpfs", "-o", "size=200k", "tmpfs", dir.path().to_str().unwrap()]).output();
    if !mount.as_ref().is_ok_and(|m| m.status.success()) {
        eprintln!("skipped: cannot mount a small tmpfs here ({mount:?})");
        return;
    }
    let out = dir.path().join("out.mcap");
    let run = ctdg(&["augment", MODEL, DEMO, "-o", out.to_str().unwrap(), "--backend", "tract"]);
    let left = listing(dir.path());
    Command::new("umount").arg(dir.path()).status().unwrap();
    assert!(!run.status.success());
    assert!(text(&run.stderr).contains("No space left on device"), "{}", text(&run.stderr));
    assert!(left.is_empty(), "left behind: {left:?}");
}
