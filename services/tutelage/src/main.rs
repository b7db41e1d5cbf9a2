//! `tutelage`: the one command-line binary. Everything is in the library.

fn main() -> anyhow::Result<()> {
    tutelage::cli::main()
}
