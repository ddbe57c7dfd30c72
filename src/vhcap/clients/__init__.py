"""Camera clients (one per capture PC): grab, segment, carve a partial hull, track features, send (issue: live capture)."""
