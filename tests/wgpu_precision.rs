//! f16 is refused up front, naming the adapter and the missing feature, on every wgpu adapter
//! without f16 shaders this machine has: the default one, and OpenGL's (Mesa's llvmpipe has no
//! `shader-f16`), which wgpu falls back to where no Vulkan driver is installed.

mod common;

use common::*;
use usv_vision::Error;
use usv_vision::dehaze::GanDehazer;
use usv_vision::device::adapter;
use usv_vision::precision::Precision;
use usv_vision::yolo::Detector;

#[test]
fn f16_is_refused_up_front_where_the_adapter_lacks_shader_f16() {
    let mut devices = Vec::new();
    devices.extend(wgpu_device("f16 refusal on the default adapter"));
    #[cfg(feature = "wgpu")]
    match usv_vision::device::wgpu_on(burn::tensor::wgpu::WgpuBackend::Gl) {
        Ok(gl) if !devices.contains(&gl) => devices.push(gl),
        Ok(_) => {}
        Err(e) => eprintln!("no OpenGL adapter to check: {e}"),
    }
    let fog = root().join("weights/dehaze-fog.safetensors");
    for device in devices {
        let adapter = adapter(&device).expect("opened by this crate");
        eprintln!("checking f16 on adapter {adapter}");
        let detector = Detector::load(yolov5s_weights(), &device)
            .unwrap()
            .with_precision(Precision::F16);
        let dehazer = GanDehazer::load(&fog, &device)
            .unwrap()
            .with_precision(Precision::F16);
        if adapter.shader_f16 {
            assert_eq!(detector.unwrap().precision(), Precision::F16);
            assert_eq!(dehazer.unwrap().precision(), Precision::F16);
            continue;
        }
        for err in [detector.err().unwrap(), dehazer.err().unwrap()] {
            let msg = err.to_string();
            eprintln!("refused: {msg}");
            assert!(matches!(err, Error::Unsupported { .. }), "{err:?}");
            assert!(
                msg.contains(&adapter.name) && msg.contains("shader-f16"),
                "{msg}"
            );
        }
    }
}
