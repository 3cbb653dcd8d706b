"""Pictures of maps and answers: contact sheets, top-down plots, 3-D views."""
