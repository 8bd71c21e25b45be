//! `esvo devices`: the Vulkan devices the loader sees.

use esvo::gpu_trace::{list_devices, DevicesReport};

use crate::{outln, print_json, Failure};

#[derive(clap::Args)]
pub struct Args {
    #[arg(long)]
    json: bool,
}

pub fn run(a: Args) -> Result<(), Failure> {
    let devices = list_devices().map_err(|e| Failure(e.to_string()))?;
    if a.json {
        print_json(&DevicesReport { devices });
        return Ok(());
    }
    if devices.is_empty() {
        outln!("no Vulkan devices");
    }
    for d in &devices {
        outln!(
            "{}: {} ({}, Vulkan {}), storage binding {} MiB, {} storage buffers/stage, {} MiB device-local, timestamps {}{}",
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
    Ok(())
}
