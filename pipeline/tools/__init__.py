"""Jobs over finished datasets and recipes: planning a new city, joint splits and cards over several cities,
and exports to other benchmarks' formats."""
