"""EC-InforMAPPO, InforMAPPO and the curriculum (torch)."""
