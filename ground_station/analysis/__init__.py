"""The formation's mathematics, with no mission in it: the characteristic loci and sigma*
(:mod:`.loci`), the uncertainty classes (:mod:`.uncertainty`), the topology after losses
(:mod:`.reconfigure`), the formation law's discrete forms (:mod:`.formation_law`), the linear
network simulation (:mod:`.network_sim`) and the paper's Section 7 case (:mod:`.paper_case`, its
figures in :mod:`.paper_figures`). Imports nothing else of the ground station."""
