//! Every side file reader on the same bytes: ep_start_end_ids, ep_lens, scene_info,
//! auto_lang_ann, embeddings (npy header + pickle + the structure CALVIN gives each).
#![no_main]
use calvin_tool::source::calvin::side;
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let d = std::env::temp_dir().join(format!("calvin-fuzz-side-{}", std::process::id()));
    std::fs::create_dir_all(&d).unwrap();
    let p = d.join("side.npy");
    std::fs::write(&p, data).unwrap();
    let _ = side::ep_start_end_ids(&p);
    let _ = side::ep_lens(&p);
    let _ = side::scene_info(&p);
    let _ = side::auto_lang_ann(&p);
    let _ = side::task_embeddings(&p);
});
