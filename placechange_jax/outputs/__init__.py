"""What a run writes for people: figures (:mod:`.figures`), the HTML pages (:mod:`.page`),
provenance (:mod:`.provenance`), ``queries.csv`` and the console summary (:mod:`.writers`)."""
