//! `esvo devices`: the Vulkan devices the loader sees and the adapters wgpu finds.

use esvo::gpu_trace::DevicesReport;

use crate::{outln, print_json, Failure};

#[derive(clap::Args)]
pub struct Args {
    #[arg(long)]
    json: bool,
}

pub fn run(a: Args) -> Result<(), Failure> {
    let report = DevicesReport::find();
    if let (Some(e), true) = (&report.vulkan_error, report.adapters.is_empty()) {
        return Err(Failure(format!("{e}; and wgpu found no adapter")));
    }
    if a.json {
        print_json(&report);
        return Ok(());
    }
    match &report.vulkan_error {
        Some(e) => outln!("Vulkan (--backend vulkan): {e}"),
        None if report.devices.is_empty() => outln!("Vulkan (--backend vulkan): no devices"),
        None => outln!("Vulkan (--backend vulkan):"),
    }
    for d in &report.devices {
        outln!(
            "  {}: {} ({}, Vulkan {}), storage binding {} MiB, {} storage buffers/stage, {} MiB device-local, timestamps {}{}",
            d.index,
            d.name,
            d.kind,
            d.api_version,
            d.max_storage_buffer_range >> 20,
            d.max_storage_buffers_per_stage,
            d.device_local_bytes >> 20,
            match d.timestamp_period_ns {
                Some(p) => format!("{p} ns/tick"),
                None => "no".into(),
            },
            if d.compute { "" } else { ", no compute queue" }
        );
    }
    if report.adapters.is_empty() {
        outln!("wgpu (--backend wgpu): no adapters");
    } else {
        outln!("wgpu (--backend wgpu):");
    }
    for d in &report.adapters {
        outln!(
            "  {}: {} ({}, {}, driver {} {}), storage binding {} MiB, {} storage buffers/stage, timestamps {}{}",
            d.index,
            d.name,
            d.api,
            d.kind,
            d.driver,
            d.driver_info,
            d.max_storage_buffer_binding_size >> 20,
            d.max_storage_buffers_per_stage,
            if d.timestamps { "yes" } else { "no" },
            if d.usable { "" } else { ", not usable by esvo" }
        );
    }
    Ok(())
}
