"""The ``bronchovo`` verbs, one module each: ``add_parser(sub)`` adds its flags, ``run(args)`` runs it."""
