# libFuzzer targets for every reader (filled in by the io area).
