//! `tgraph adapters`: every adapter wgpu can see, with the limits that matter to tgraph.
use tgraph::gpu::{best_adapter_index, list_adapters, LAVAPIPE_HINT};
use tgraph::ops::linear::PortableGemm;

#[derive(clap::Args)]
pub struct Args {
    /// Print JSON instead of a table.
    #[arg(long)]
    pub json: bool,
}

fn mib(b: u64) -> String {
    format!("{} MiB", b >> 20)
}

pub fn run(args: Args) -> anyhow::Result<()> {
    let list = list_adapters();
    if args.json {
        println!("{}", serde_json::to_string_pretty(&list)?);
        return Ok(());
    }
    if list.is_empty() {
        anyhow::bail!("no GPU adapter found. {LAVAPIPE_HINT}");
    }
    for (k, a) in list.iter().enumerate() {
        println!("#{k} {} ({})", a.name, a.backend);
        println!("    type               {}", a.device_type);
        println!("    driver             {} {}", a.driver, a.driver_info);
        if !a.pci_bus_id.is_empty() {
            println!("    PCI bus id         {}", a.pci_bus_id);
        }
        println!("    max storage binding {}", mib(a.max_storage_binding));
        println!("    max buffer          {}", mib(a.max_buffer_size));
        println!("    workgroup memory    {} KiB", a.max_workgroup_memory / 1024);
        println!("    invocations/group   {}", a.max_invocations_per_workgroup);
        println!("    subgroup size       {}..{}", a.subgroup_min_size, a.subgroup_max_size);
        println!("    timestamp queries   {}", if a.timestamps { "yes" } else { "no" });
        println!("    shader f16          {}", if a.shader_f16 { "yes" } else { "no" });
        let dense = PortableGemm::for_limits(a.max_invocations_per_workgroup, a.max_workgroup_memory);
        println!("    portable GEMM       {}", dense.describe());
    }
    // What the commands open without --adapter or WGPU_ADAPTER_NAME.
    if let Some(k) = best_adapter_index().filter(|&k| k < list.len()) {
        let a = &list[k];
        println!("best: #{k} {} ({}), {} {}", a.name, a.backend, a.driver, a.driver_info);
    }
    Ok(())
}
