//! The `omt-actor` binary: start-up only; the work is in the library.

fn main() -> std::process::ExitCode {
    // Before any thread starts: an actor frees and decodes about 10 MB of weights several times a
    // second, and keeping the freed heap saves it faulting those pages in again each time.
    omt_common::cli::keep_freed_heap(256);
    omt_common::cli::main(omt_actor::cli::run)
}
