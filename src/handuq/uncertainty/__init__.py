"""The uncertainty family: Gaussians over the 21 x 3 joints, the heads that read them out of a
feature vector, and the paper's losses (NLL and the sample MSE)."""
