"""dmarl.recon"""
