"""The console scripts: ``placechange`` (:mod:`.main`), ``placechange-query``, ``placechange-bank``
and ``placechange-report``, over one Hydra bootstrap (:mod:`.hydra_app`)."""
