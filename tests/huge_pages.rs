//! `cpu::malloc_for_the_pool` puts the heap on huge pages after each pass on the pool
//! (`cpu::heap_on_huge_pages`). A program of its own (`harness = false`): the malloc settings
//! are process-wide, and a program makes them first thing, before any other thread exists (a
//! test harness's threads would each have had a malloc arena of their own by then, and the
//! pool's thread could take one of those rather than the heap).

/// Whether this kernel can back memory with transparent huge pages on request and collapse
/// pages already touched into them (`MADV_COLLAPSE`, Linux 6.1): why not, where it cannot.
fn huge_pages_unavailable() -> Option<String> {
    if !cfg!(all(target_os = "linux", target_env = "gnu")) {
        return Some("not Linux with glibc".into());
    }
    let enabled = std::fs::read_to_string("/sys/kernel/mm/transparent_hugepage/enabled")
        .unwrap_or_else(|_| "[never]".into());
    if enabled.contains("[never]") {
        return Some(format!("transparent huge pages off ({})", enabled.trim()));
    }
    let release = std::fs::read_to_string("/proc/sys/kernel/osrelease").unwrap_or_default();
    let mut parts = release
        .trim()
        .split(['.', '-'])
        .map(|p| p.parse::<u32>().unwrap_or(0));
    let (major, minor) = (parts.next().unwrap_or(0), parts.next().unwrap_or(0));
    ((major, minor) < (6, 1)).then(|| format!("Linux {} has no MADV_COLLAPSE", release.trim()))
}

/// The heap's bytes on huge pages, from `/proc/self/smaps`.
fn heap_huge_bytes() -> usize {
    let smaps = std::fs::read_to_string("/proc/self/smaps").expect("/proc/self/smaps");
    let mut in_heap = false;
    let mut kib = 0;
    for line in smaps.lines() {
        if line.contains('-') && line.split_whitespace().count() >= 5 {
            in_heap = line.ends_with("[heap]");
        } else if in_heap && let Some(v) = line.strip_prefix("AnonHugePages:") {
            kib += v
                .trim()
                .trim_end_matches("kB")
                .trim()
                .parse::<usize>()
                .unwrap_or(0);
        }
    }
    kib * 1024
}

fn main() -> std::process::ExitCode {
    let set = usv_vision::cpu::malloc_for_the_pool();
    println!("test a_pass_on_the_pool_puts_the_heap_it_grew_on_huge_pages ...");
    if let Some(why) = huge_pages_unavailable() {
        println!("skipped: {why}");
        return std::process::ExitCode::SUCCESS;
    }
    match a_pass_on_the_pool_puts_the_heap_it_grew_on_huge_pages(set) {
        Ok(()) => {
            println!("test result: ok. 1 passed; 0 failed");
            std::process::ExitCode::SUCCESS
        }
        Err(why) => {
            println!("FAILED: {why}\ntest result: FAILED. 0 passed; 1 failed");
            std::process::ExitCode::FAILURE
        }
    }
}

fn a_pass_on_the_pool_puts_the_heap_it_grew_on_huge_pages(set: bool) -> Result<(), String> {
    if !set {
        return Err("glibc's malloc options were refused".into());
    }
    let before = heap_huge_bytes();
    // A pass that leaves 24 MiB allocated (under the 32 MiB threshold: from the heap), as a
    // model's weights and maps stay between passes.
    let kept: Vec<u8> = usv_vision::cpu::on_pool(|| vec![1u8; 24 << 20]);
    let after = heap_huge_bytes();
    println!("the heap on huge pages: {before} bytes before the pass, {after} after");
    if after < before + (16 << 20) {
        return Err(format!(
            "a pass that grew the heap by 24 MiB left {after} bytes of it on huge pages ({before} before)"
        ));
    }
    if !kept.iter().all(|&v| v == 1) {
        return Err("the buffer's contents changed".into());
    }
    Ok(())
}
